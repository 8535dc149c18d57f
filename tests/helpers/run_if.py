"""``RunIf``: skip a test unless the machine has what it needs, with the reason in the report
(after lightning-hydra-template's ``tests/helpers/run_if.py``).

    @RunIf(min_gpus=1)
    def test_on_cuda(): ...
"""

from __future__ import annotations

import pytest
import torch


def RunIf(min_gpus: int = 0, **kwargs) -> pytest.MarkDecorator:
    """A ``pytest.mark.skipif`` that skips unless every requirement holds: ``min_gpus`` CUDA
    devices. ``kwargs`` go to ``skipif``."""
    missing = []
    if min_gpus and torch.cuda.device_count() < min_gpus:
        missing.append(f"{min_gpus} CUDA GPU(s), found {torch.cuda.device_count()}")
    reason = f"requires {' and '.join(missing) or 'nothing'}"
    return pytest.mark.skipif(bool(missing), reason=reason, **kwargs)
