"""Shared fixtures. Single training runs in the tests skip the main job's sdv_prior stage and
its final closed-loop evaluation."""

import os

import pytest

from tests.helpers.env import clean_env

os.environ.setdefault("INMP_FINAL_EVAL_EPISODES", "0")
os.environ.setdefault("INMP_SDV_PRIOR", "false")  # the sdv_prior stage after a single run


@pytest.fixture(scope="module")
def env(tmp_path_factory, request) -> dict:
    """The environment of this module's ``python -m inmp.train`` / ``inmp.evaluate``
    subprocesses (``tests.helpers.env.clean_env``): outputs, data cache and HOME in one fresh dir
    per module, so the module's runs share the data cache and the auto-trained teachers."""
    name = request.module.__name__.rsplit(".", 1)[-1].removeprefix("test_")
    return clean_env(tmp_path_factory.mktemp(name))
