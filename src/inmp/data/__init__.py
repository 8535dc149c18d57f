"""Data: the sample / batch contract, the embedded world's episode store, flow, the datamodule.

``InmpDataModule`` is resolved lazily so that ``inmp.model`` / ``inmp.losses`` importing the
contract (``inmp.core.sample``, re-exported here) never pulls in Lightning.
"""

from inmp.core.sample import Batch, Sample, collate

__all__ = ["Batch", "InmpDataModule", "Sample", "collate"]


def __getattr__(name: str):
    if name == "InmpDataModule":
        from inmp.data.datamodule import InmpDataModule

        return InmpDataModule
    raise AttributeError(f"module 'inmp.data' has no attribute {name!r}")
