"""Checkpoints of a training run: plain tensors, dicts, numbers and strings only.

Files load with ``torch.load(..., weights_only=True)``, so a checkpoint from elsewhere never
runs code. RNG states (torch, numpy's legacy global state, Python's ``random``) are stored as
tensors so that ``--resume`` continues bit-identically.
"""

from __future__ import annotations

import os
import random
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import torch

from fusionloc.atomic import atomic_path
from fusionloc.errors import OutputError, TrainingError

FORMAT = "fusionloc-posenet-1"
LAST = "checkpoint_last.pt"
BEST = "checkpoint_best.pt"
SWA = "checkpoint_swa.pt"
CHECKPOINTS = {"best": BEST, "last": LAST, "swa": SWA}


def save_checkpoint(path: str | os.PathLike[str], payload: dict[str, Any]) -> None:
    """Write ``payload`` (tagged with the format name) atomically to ``path``; a write that fails (a full
    disk: torch reports it as a RuntimeError of its zip writer) leaves ``path`` as it was. The temporary
    file of an earlier write of ``path`` that was killed is removed (one process writes a run's checkpoints)."""
    target = Path(path)
    for stale in target.parent.glob(f".{target.name}.*.tmp"):
        stale.unlink()
    with atomic_path(path) as tmp:
        try:
            torch.save({"format": FORMAT, **payload}, tmp)
        except RuntimeError as err:
            free = shutil.disk_usage(tmp.parent).free
            raise OutputError(f"{path}: cannot write the checkpoint ({free} bytes free on its file system; "
                              f"torch: {str(err).splitlines()[0][:120]})") from err


def copy_checkpoint(src: str | os.PathLike[str], dst: str | os.PathLike[str]) -> None:
    """Make ``dst`` an atomic copy of ``src`` (a hard link where the file system allows)."""
    with atomic_path(dst) as tmp:
        tmp.unlink()
        try:
            os.link(src, tmp)
        except OSError:
            shutil.copyfile(src, tmp)


def load_weights_only(path: str | os.PathLike[str], what: str) -> Any:
    """``torch.load`` onto the CPU with ``weights_only=True`` (a file from elsewhere never runs code);
    ``what`` names the file in errors ("checkpoint", "pretrained weights file")."""
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except FileNotFoundError as err:
        raise TrainingError(f"{path}: {what} not found") from err
    except Exception as err:  # unpickling errors have many types; all mean "not a weights-only file"
        first = str(err).splitlines()[0] if str(err) else ""
        raise TrainingError(f"{path}: {what} is not loadable with weights_only "
                            f"({type(err).__name__}: {first})") from err


def load_checkpoint(path: str | os.PathLike[str]) -> dict[str, Any]:
    """Read a checkpoint written by :func:`save_checkpoint` onto the CPU (weights only)."""
    data = load_weights_only(path, "checkpoint")
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        raise TrainingError(f"{path}: not a fusionloc PoseNet checkpoint (expected format {FORMAT!r})")
    return data


def capture_rng_state() -> dict[str, Any]:
    """RNG states of torch (CPU and CUDA), numpy's global state and Python's ``random``."""
    _, np_keys, np_pos, np_has_gauss, np_gauss = np.random.get_state()  # noqa: NPY002 (legacy state is saved)
    py_version, py_state, py_gauss = random.getstate()
    state: dict[str, Any] = {
        "torch": torch.get_rng_state(),
        "numpy_keys": torch.from_numpy(np.asarray(np_keys, dtype=np.int64)),
        "numpy_pos": int(np_pos), "numpy_has_gauss": int(np_has_gauss), "numpy_gauss": float(np_gauss),
        "python_version": int(py_version), "python_state": torch.tensor(py_state, dtype=torch.int64),
        "python_gauss": py_gauss,
    }
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def restore_rng_state(state: dict[str, Any]) -> None:
    """Inverse of :func:`capture_rng_state`."""
    torch.set_rng_state(state["torch"])
    np.random.set_state((  # noqa: NPY002 (legacy state is restored)
        "MT19937", state["numpy_keys"].numpy().astype(np.uint32), state["numpy_pos"],
                         state["numpy_has_gauss"], state["numpy_gauss"]))
    random.setstate((state["python_version"], tuple(int(v) for v in state["python_state"].tolist()),
                     state["python_gauss"]))
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])
