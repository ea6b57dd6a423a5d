"""The training loop's cadence rule and timer."""

from __future__ import annotations

import torch

from torchrl_modip.training.timing import Timer, due


def test_due_marks_each_crossed_point_once():
    """Collector batches of 7 steps cross the points 20 and 40 of a 20-step cadence at 21 and
    42; a run resumed at 21 with a 10-step cadence first acts at 35 (having crossed 30)."""
    steps = list(range(0, 43, 7))
    assert [b for a, b in zip(steps, steps[1:]) if due(a, b, 20)] == [21, 42]
    assert [b for a, b in zip(steps, steps[1:]) if due(a, b, 1)] == steps[1:]
    resumed = [21, 28, 35, 42]
    assert [b for a, b in zip(resumed, resumed[1:]) if due(a, b, 10)] == [35, 42]
    assert not due(20, 20, 20) and due(19, 20, 20)


def test_timer_windows_counts_and_totals():
    totals = {"eval_s": 1.0}
    timer = Timer(totals)
    timer.add("collection_s", 0.5, 250)
    with timer("finetune_s", 3):
        pass
    window = timer.window()
    assert window["collection_s"] == (0.5, 250) and window["finetune_s"][1] == 3
    assert timer.window() == {}  # the window is cleared, the totals are not
    timer.add("collection_s", 0.25, 10)
    assert totals["collection_s"] == 0.75 and totals["eval_s"] == 1.0

    module = torch.nn.Linear(2, 2)
    remove = timer.time_calls(module, "planning_s")
    module(torch.zeros(1, 2))
    module(torch.zeros(1, 2))
    remove()
    module(torch.zeros(1, 2))
    assert timer.window()["planning_s"][1] == 2
