"""The demo's steps run at the same time: each one's output, wall and CPU seconds, and a failure that stops the rest."""

import sys
import time

import pytest

from fusionloc.errors import FusionlocError
from fusionloc.tools.demo import PRESETS, Demo

BUSY = "import time\nt = time.process_time()\nwhile time.process_time() - t < {cpu}: pass\nprint('{text}')\n"


def test_steps_together_echo_their_lines_and_keep_their_own_cpu_seconds(tmp_path, capsys):
    demo = Demo(tmp_path, PRESETS["tiny"])
    start = time.perf_counter()
    finished = demo.run_together([("first step", [sys.executable, "-c", BUSY.format(cpu=0.6, text="first done")]),
                                  ("second step", [sys.executable, "-c", BUSY.format(cpu=0.1, text="second done")])])
    wall = time.perf_counter() - start
    out = capsys.readouterr().out
    assert "[first step] first done" in out and "[second step] second done" in out
    assert finished == demo.steps  # both logged, in the order they finished
    steps = {step.title: step for step in demo.steps}
    assert set(steps) == {"first step", "second step"} and all(step.together for step in steps.values())
    # each step's CPU time is its own process's, not the sum of both
    assert 0.55 <= steps["first step"].cpu_seconds < 0.6 + 0.5
    assert 0.05 <= steps["second step"].cpu_seconds < 0.1 + 0.5
    assert steps["second step"].seconds <= steps["first step"].seconds <= wall
    assert (tmp_path / "logs" / "first_step.log").read_text().strip() == "first done"


def test_a_failing_step_stops_the_others_and_names_its_log(tmp_path):
    demo = Demo(tmp_path, PRESETS["tiny"])
    start = time.perf_counter()
    with pytest.raises(FusionlocError, match=r"demo step 'broken' failed \(exit 3; its output is in .*broken\.log\)"):
        demo.run_together([("sleeper", [sys.executable, "-c", "import time; time.sleep(60)"]),
                           ("broken", [sys.executable, "-c", "import sys; print('bad input'); sys.exit(3)"])])
    assert time.perf_counter() - start < 30  # the sleeper was stopped, not waited for
    assert (tmp_path / "logs" / "broken.log").read_text().strip() == "bad input"
    assert demo.steps == []
