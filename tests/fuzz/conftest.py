"""The fuzz suite prints how many inputs each reader took (profile: ``FUSIONLOC_FUZZ``, see fuzzkit)."""

from __future__ import annotations

from fuzzkit import INPUTS, PROFILE


def pytest_terminal_summary(terminalreporter, exitstatus, config):  # noqa: ARG001 (pytest's hook signature)
    if not INPUTS:
        return
    terminalreporter.section(f"fuzz inputs per reader (profile {PROFILE})")
    width = max(len(name) for name in INPUTS)
    for name, count in sorted(INPUTS.items()):
        terminalreporter.write_line(f"{name:{width}}  {count:>7}")
