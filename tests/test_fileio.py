"""Whole-or-nothing writes and checkpoint opening errors that name the file."""

import numpy as np
import pytest

from xsys_jax import fileio


def test_atomic_writes_replace_whole_and_leave_no_temporary(tmp_path):
    p = fileio.write_text_atomic(tmp_path / "sub" / "t.md", "one\n")
    fileio.write_text_atomic(p, "two\n")
    assert p.read_text() == "two\n"
    n = fileio.write_npz_atomic(tmp_path / "a.npz", {"x": np.arange(3)})
    with fileio.open_npz(n, "test file") as d:
        np.testing.assert_array_equal(d["x"], [0, 1, 2])
    assert sorted(q.name for q in tmp_path.rglob("*")) == ["a.npz", "sub", "t.md"]


def test_open_npz_names_the_file_and_what_it_should_be(tmp_path):
    with pytest.raises(FileNotFoundError, match="policy checkpoint .*nope.npz does not exist"):
        fileio.open_npz(tmp_path / "nope.npz", "policy checkpoint")
    (tmp_path / "bad.npz").write_text("text")
    with pytest.raises(KeyError, match="bad.npz is not an .npz policy checkpoint"):
        fileio.open_npz(tmp_path / "bad.npz", "policy checkpoint", KeyError)
    np.save(tmp_path / "one.npy", np.zeros(2))
    with pytest.raises(ValueError, match="it is an .npy file"):
        fileio.open_npz(tmp_path / "one.npy", "policy checkpoint")
