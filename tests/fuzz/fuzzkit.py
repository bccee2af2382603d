"""Shared pieces of the fuzz suite: the hypothesis profile, the count of inputs per reader, the
check that an input gave a result or a one-line FusionlocError, and YAML value strategies.

``FUSIONLOC_FUZZ=long`` (``make fuzz``) runs 10 000 inputs per reader; the default is a CI-sized run.
"""

from __future__ import annotations

import os
from collections import Counter
from collections.abc import Callable
from datetime import timedelta
from typing import Any

from hypothesis import HealthCheck, settings
from hypothesis import strategies as st

from fusionloc.errors import FusionlocError

PROFILES = {"ci": 50, "long": 10_000}
PROFILE = os.environ.get("FUSIONLOC_FUZZ", "ci")
if PROFILE not in PROFILES:
    raise ValueError(f"FUSIONLOC_FUZZ={PROFILE!r}: expected one of {sorted(PROFILES)}")
FUZZ = settings(max_examples=PROFILES[PROFILE], deadline=timedelta(seconds=5), derandomize=PROFILE == "ci",
                database=None, suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large,
                                                      HealthCheck.filter_too_much])


INPUTS: Counter[str] = Counter()


def outcome(reader: str, fn: Callable[..., Any], *args: Any, **kwargs: Any) -> Any:
    """``fn(*args)``, or the FusionlocError it raised, checked to be one non-empty line; any other
    exception propagates (and fails the test). Counts the input for ``reader``."""
    INPUTS[reader] += 1
    try:
        return fn(*args, **kwargs)
    except FusionlocError as err:
        text = str(err)
        assert text.strip() and "\n" not in text, f"{type(err).__name__} is not one line: {text!r}"
        return err


def failed(result: Any) -> bool:
    return isinstance(result, FusionlocError)


SCALARS = (st.none() | st.booleans() | st.integers(-(2**70), 2**70) | st.floats()
           | st.text(max_size=8) | st.sampled_from(["", "nan", "1e999", "pinhole", "fisheye", "plumb_bob"]))
YAML_VALUES = st.recursive(SCALARS, lambda inner: st.lists(inner, max_size=6)
                           | st.dictionaries(st.text(max_size=6), inner, max_size=4), max_leaves=20)
NUMBERS = st.floats(allow_nan=True, allow_infinity=True) | st.integers(-(2**64), 2**64)
MATRICES = st.integers(0, 5).flatmap(lambda n: st.lists(st.lists(NUMBERS, min_size=n, max_size=n), max_size=5))
REPLACEMENTS = YAML_VALUES | MATRICES | st.lists(NUMBERS, max_size=17)


@st.composite
def mutated(draw: Any, doc: Any) -> Any:
    """``doc`` (plain YAML values) with one to three places deleted or replaced by arbitrary values."""
    import copy

    doc = copy.deepcopy(doc)
    for _ in range(draw(st.integers(1, 3))):
        node, parent, key = doc, None, None
        while isinstance(node, (dict, list)) and node and draw(st.booleans()):
            keys = list(node) if isinstance(node, dict) else list(range(len(node)))
            key = draw(st.sampled_from(keys))
            parent, node = node, node[key]
        if parent is None:
            continue
        if isinstance(parent, dict) and draw(st.booleans()):
            del parent[key]
        else:
            parent[key] = draw(REPLACEMENTS)
    return doc
