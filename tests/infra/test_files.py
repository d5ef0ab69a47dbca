"""infra.files: durable atomic outputs (issue 14, item 3). The data is fsync'ed before the rename and the folder after
it, so a power cut just after a "written" output cannot leave an empty file; modes come from the umask without the
umask ever being read or set at run time (it is process-wide: threads writing in parallel would see it change).

A power cut cannot be staged here; what can be checked is the order of the system calls that make it safe, recorded
on the real calls (they still run) with the path each file descriptor refers to.
"""

from __future__ import annotations

import os
import threading

import pytest

from infra import files


@pytest.fixture
def syscalls(monkeypatch):
    """Every fsync (with the path its descriptor names) and every rename, in order; the real calls still run."""
    calls: list[tuple[str, str]] = []
    real_fsync, real_replace = os.fsync, os.replace

    def fsync(fd):
        calls.append(("fsync", os.readlink(f"/proc/self/fd/{fd}")))
        return real_fsync(fd)

    def replace(a, b):
        calls.append(("replace", f"{os.path.realpath(a)} -> {os.path.realpath(os.path.dirname(b))}"))
        return real_replace(a, b)

    monkeypatch.setattr(os, "fsync", fsync)
    monkeypatch.setattr(os, "replace", replace)
    return calls


def _umask(mask: int):
    """Set the test process's umask (before the writers run; restored by the caller)."""
    return os.umask(mask)


def test_a_replaced_file_is_synced_before_the_rename_and_its_folder_after(tmp_path, syscalls):
    out = tmp_path / "out.json"
    with files.replacing(out, ".json") as tmp:
        with open(tmp, "w") as f:
            f.write("{}")
    assert out.read_text() == "{}"
    folder = os.path.realpath(tmp_path)
    kinds = [k for k, _ in syscalls]
    assert kinds == ["fsync", "replace", "fsync"], syscalls
    assert syscalls[0][1] == os.path.realpath(tmp) and os.path.dirname(syscalls[0][1]) == folder
    assert syscalls[1][1] == f"{os.path.realpath(tmp)} -> {folder}"
    assert syscalls[2][1] == folder, "the folder is synced after the rename, so the new name is on disk"


def test_an_installed_folder_syncs_every_file_and_folder_below_it_first(tmp_path, syscalls):
    tmp = files.new_temp_dir(tmp_path)
    os.mkdir(os.path.join(tmp, "sub"))
    for name in ("a.png", os.path.join("sub", "b.png")):
        with open(os.path.join(tmp, name), "wb") as f:
            f.write(b"x")
    files.install(tmp, tmp_path / "plots")
    i = next(n for n, (k, _) in enumerate(syscalls) if k == "replace")
    before = {p for k, p in syscalls[:i] if k == "fsync"}
    assert before == {os.path.join(tmp, "a.png"), os.path.join(tmp, "sub", "b.png"), os.path.join(tmp, "sub"), tmp}
    assert syscalls[i + 1:] == [("fsync", os.path.realpath(tmp_path))]
    assert (tmp_path / "plots" / "sub" / "b.png").read_bytes() == b"x"


def test_a_failed_write_leaves_the_old_output_and_no_temporary(tmp_path):
    out = tmp_path / "out.txt"
    out.write_text("old")
    with pytest.raises(RuntimeError):
        with files.replacing(out) as tmp:
            with open(tmp, "w") as f:
                f.write("half")
            raise RuntimeError("the writer failed")
    assert out.read_text() == "old"
    assert os.listdir(tmp_path) == ["out.txt"]


@pytest.mark.parametrize("mask,file_mode,dir_mode", [(0o022, 0o644, 0o755), (0o077, 0o600, 0o700), (0o002, 0o664, 0o775)])
def test_outputs_take_the_umask_without_the_umask_being_touched(tmp_path, mask, file_mode, dir_mode):
    old = _umask(mask)
    try:
        with pytest.MonkeyPatch.context() as mp:
            mp.setattr(os, "umask", lambda _m: (_ for _ in ()).throw(AssertionError("os.umask called")))
            with files.replacing(tmp_path / "f.csv") as tmp:
                open(tmp, "w").close()
            d = files.new_temp_dir(tmp_path)
            files.install(d, tmp_path / "folder")
            assert files.cannot_write_in(tmp_path) is None
    finally:
        os.umask(old)
    assert (tmp_path / "f.csv").stat().st_mode & 0o777 == file_mode
    assert (tmp_path / "folder").stat().st_mode & 0o777 == dir_mode


def test_files_other_threads_create_meanwhile_keep_the_umask(tmp_path):
    """The race the old umask toggle had: 4 writer threads replacing outputs while another thread creates plain
    files; every plain file gets exactly what the umask gives (bounded: 200 outputs, 400 plain files)."""
    old = _umask(0o022)
    bad: list[int] = []
    try:
        def writer(k):
            for i in range(50):
                with files.replacing(tmp_path / f"w{k}_{i % 3}.txt") as tmp:
                    open(tmp, "w").close()

        def creator():
            for i in range(400):
                p = tmp_path / f"plain{i}"
                with open(p, "w"):
                    pass
                mode = p.stat().st_mode & 0o777
                if mode != 0o644:
                    bad.append(mode)
                p.unlink()

        threads = [threading.Thread(target=writer, args=(k,)) for k in range(4)] + [threading.Thread(target=creator)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(timeout=60)
        assert not any(t.is_alive() for t in threads)
    finally:
        os.umask(old)
    assert bad == []


def test_temporary_names_carry_host_and_pid_for_the_stale_sweep(tmp_path):
    p = files.new_temp_file(tmp_path, ".parquet")
    assert os.path.basename(p).startswith(files.temp_prefix()) and p.endswith(".parquet")
    assert files.remove_stale_temporaries(str(tmp_path)) == [], "this process is alive: its temporaries stay"
