"""Checkpoints are signed: a state saved by a `Checkpoint` reads back under its key, and any
other file at its path (a pickle planted in the artifact store, a damaged or foreign-keyed
checkpoint) is refused without being unpickled."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
import torch

from agents.training import CHECKPOINT_MAGIC, Checkpoint, CheckpointRefused

KEY = b"k" * 32


class Planted:
    """A pickle that, once unpickled, leaves a file behind: what a hostile checkpoint would run."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self) -> tuple[object, tuple[str]]:
        return (os.makedirs, (str(self.marker),))


def test_a_saved_state_reads_back_under_its_key_and_reports_the_resume(tmp_path: Path) -> None:
    resumed: list[Path] = []
    path = tmp_path / "job.ckpt"
    state = {"step": 3, "weights": torch.arange(4.0), "rng": np.random.default_rng(1)}
    Checkpoint(path, key=KEY).save(state)
    assert path.read_bytes().startswith(CHECKPOINT_MAGIC)
    loaded = Checkpoint(path, key=KEY, on_resume=resumed.append).load()
    assert loaded is not None and loaded["step"] == 3
    assert torch.equal(loaded["weights"], torch.arange(4.0))
    assert loaded["rng"].random() == np.random.default_rng(1).random()
    assert resumed == [path]
    assert Checkpoint(tmp_path / "none.ckpt", key=KEY, on_resume=resumed.append).load() is None
    assert resumed == [path]


@pytest.mark.parametrize("planted", ["unsigned", "other key", "one byte changed"])
def test_a_file_not_signed_with_the_key_is_refused_and_never_unpickled(
    tmp_path: Path, planted: str
) -> None:
    marker = tmp_path / "ran"
    path = tmp_path / "job.ckpt"
    if planted == "unsigned":  # a plain torch.save, as the checkpoints were written before
        torch.save({"config": Planted(marker)}, path)
    else:
        Checkpoint(path, key=b"another" if planted == "other key" else KEY).save(
            {"config": Planted(marker)}
        )
        if planted == "one byte changed":
            data = bytearray(path.read_bytes())
            data[-100] ^= 1
            path.write_bytes(bytes(data))
        assert not marker.exists()  # saving pickles it, and runs nothing
    with pytest.raises(CheckpointRefused, match="not a checkpoint signed with this service's key"):
        Checkpoint(path, key=KEY).load()
    assert not marker.exists()
