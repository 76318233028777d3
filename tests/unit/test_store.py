"""File mechanics of pipeline.store that no stage exercises on this machine's file system."""

import errno
import os

import pytest

from pipeline import store


def test_link_or_copy_links_where_the_file_system_allows(tmp_path):
    src = tmp_path / "a.parquet"
    src.write_bytes(b"abc")
    assert store.link_or_copy(src, tmp_path / "b" / "a.parquet") == "link"
    assert os.stat(src).st_nlink == 2


@pytest.mark.parametrize("code", [errno.EXDEV, errno.EPERM, errno.EOPNOTSUPP, errno.EMLINK])
def test_link_or_copy_copies_where_links_are_impossible(tmp_path, monkeypatch, code):
    """Across devices or on a file system without hard links the bytes are copied (this path
    once raised NameError: nobody had run it)."""
    src = tmp_path / "a.parquet"
    src.write_bytes(b"abc" * 1000)

    def no_links(*args, **kwargs):
        raise OSError(code, os.strerror(code))

    monkeypatch.setattr(os, "link", no_links)
    dst = tmp_path / "b" / "a.parquet"
    assert store.link_or_copy(src, dst) == "copy"
    assert dst.read_bytes() == src.read_bytes() and os.stat(src).st_nlink == 1
    assert [p.name for p in dst.parent.iterdir()] == ["a.parquet"]  # no temporary left


def test_link_or_copy_raises_other_errors(tmp_path, monkeypatch):
    src = tmp_path / "a.parquet"
    src.write_bytes(b"abc")

    def full(*args, **kwargs):
        raise OSError(errno.ENOSPC, "no space")

    monkeypatch.setattr(os, "link", full)
    with pytest.raises(OSError, match="no space"):
        store.link_or_copy(src, tmp_path / "b" / "a.parquet")
    assert not list((tmp_path / "b").iterdir())
