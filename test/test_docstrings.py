"""The ``Examples:`` blocks of the public parts' docstrings run as written (doctest)."""

from __future__ import annotations

import doctest

import pytest
import torch

from torchrl_modip.data import OfflineOnlineBuffer
from torchrl_modip.modules import Critic, LatentWorldModel, make_diffusion_actor
from torchrl_modip.objectives import DiffusionBCLoss, MODIPLoss, TDMPC2PolicyLoss
from torchrl_modip.planners import DPGuidedMPPIPlanner

DOCUMENTED = [
    LatentWorldModel,
    Critic,
    make_diffusion_actor,
    MODIPLoss,
    DiffusionBCLoss,
    TDMPC2PolicyLoss,
    DPGuidedMPPIPlanner,
    OfflineOnlineBuffer,
]


@pytest.mark.parametrize("obj", DOCUMENTED, ids=lambda obj: obj.__name__)
def test_docstring_examples_run(obj):
    # Only the object's own docstring, not its methods': the example is the object's.
    tests = doctest.DocTestFinder(recurse=False).find(obj, obj.__name__)
    examples = [test for test in tests if test.examples]
    assert examples, f"{obj.__name__} has no Examples: block in its docstring"
    assert "Examples:" in obj.__doc__
    runner = doctest.DocTestRunner(optionflags=doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE)
    torch.manual_seed(0)
    for test in examples:
        runner.run(test)
    result = runner.summarize(verbose=False)
    assert result.failed == 0, f"{result.failed} of {result.attempted} examples failed (above)"
