"""Writing a result never replaces what stands at the output path.

`ehopt.io` writes atomically (temporary sibling, rename) only onto a regular file
or a new path; a symbolic link stays a link (its target is written), a FIFO or
device is written in place, a directory is refused. New files and folders get
the umask's mode, replaced ones keep theirs. ``--out -`` is standard output for
the commands that write one text file; folder and FMU commands refuse it.

Every path here lies in the test's own temporary folder; FIFOs stand in for
devices (a character device node is tried with ``os.mknod`` and skipped where
that is not allowed).
"""

from __future__ import annotations

import contextlib
import csv
import io
import os
import stat
import threading
from pathlib import Path

import pytest

from ehopt import cli
from ehopt.io import (
    open_output,
    output_folder,
    read_summary,
    write_file,
    write_files,
    write_results,
)
from ehopt.report.document import Report, Section, Text, write_report

SIM = ["simulate", "--kp", "3", "--kd", "3", "--t-final", "0.2", "--dt", "0.01"]


@contextlib.contextmanager
def umask(mask: int):
    """Run the block under ``mask`` (the umask is per process: safe under xdist)."""
    old = os.umask(mask)
    try:
        yield
    finally:
        os.umask(old)


def mode(path: Path) -> int:
    return stat.S_IMODE(os.stat(path).st_mode)


def run(capsys, args) -> tuple[int, str, str]:
    code = cli.main([str(a) for a in args])
    out, err = capsys.readouterr()
    return code, out, err


class FifoReader:
    """Reads a FIFO to its end in a thread; `join` unblocks it if no writer ever came."""

    def __init__(self, path: Path) -> None:
        self.path, self.data = path, b""
        self.thread = threading.Thread(target=self._read, daemon=True)
        self.thread.start()

    def _read(self) -> None:
        with open(self.path, "rb") as fh:
            self.data = fh.read()

    def join(self, timeout: float = 120.0) -> bytes:
        self.thread.join(timeout)
        if self.thread.is_alive():  # nobody wrote: open once for writing to release it
            os.close(os.open(self.path, os.O_WRONLY | os.O_NONBLOCK))
            self.thread.join(10)
            raise AssertionError(f"nothing was written to the FIFO {self.path}")
        return self.data


@pytest.fixture(scope="module")
def reference_csv(tmp_path_factory) -> bytes:
    """The CSV of `SIM` written to a plain new file."""
    path = tmp_path_factory.mktemp("ref") / "run.csv"
    assert cli.main([*SIM, "--out", str(path)]) == 0
    return path.read_bytes()


def csv_rows(data: bytes) -> list[list[str]]:
    return list(csv.reader(io.StringIO(data.decode(), newline="")))


def leftovers(folder: Path) -> list[str]:
    """Hidden temporary names left in ``folder``."""
    return sorted(p.name for p in folder.iterdir() if p.name.startswith("."))


# ----------------------------------------------------------------------------- FIFO, device


def test_simulate_onto_a_fifo_writes_through_it(tmp_path, capsys, reference_csv):
    fifo = tmp_path / "pipe.csv"
    os.mkfifo(fifo)
    reader = FifoReader(fifo)
    code, stdout, _ = run(capsys, [*SIM, "--out", fifo])
    data = reader.join()
    assert code == 0 and f"wrote {fifo}" in stdout
    assert data == reference_csv
    assert stat.S_ISFIFO(os.lstat(fifo).st_mode)  # still a FIFO, not a file put in its place
    assert leftovers(tmp_path) == []


def test_write_file_onto_a_fifo(tmp_path):
    fifo = tmp_path / "pipe"
    os.mkfifo(fifo, 0o600)
    reader = FifoReader(fifo)
    write_file(fifo, "a,b\n1,2\n")
    assert reader.join() == b"a,b\n1,2\n"
    assert stat.S_ISFIFO(os.lstat(fifo).st_mode) and mode(fifo) == 0o600


def test_a_symlink_to_a_fifo_is_written_through(tmp_path):
    fifo = tmp_path / "pipe"
    os.mkfifo(fifo)
    link = tmp_path / "link"
    link.symlink_to(fifo)
    reader = FifoReader(fifo)
    write_file(link, b"bytes\n")
    assert reader.join() == b"bytes\n"
    assert link.is_symlink() and stat.S_ISFIFO(os.lstat(fifo).st_mode)
    assert leftovers(tmp_path) == []


def test_write_file_onto_a_character_device(tmp_path):
    node = tmp_path / "null"
    try:
        os.mknod(node, 0o666 | stat.S_IFCHR, os.makedev(1, 3))  # the null device's numbers
    except (PermissionError, OSError) as err:
        pytest.skip(f"cannot make a device node here: {err}")
    try:
        os.close(os.open(node, os.O_WRONLY))
    except OSError as err:  # e.g. a nodev mount
        pytest.skip(f"cannot open a device node here: {err}")
    write_file(node, "discarded\n")
    assert stat.S_ISCHR(os.lstat(node).st_mode)
    assert leftovers(tmp_path) == []


# ----------------------------------------------------------------------------- standard output


def test_out_dash_writes_the_csv_to_stdout(capsys, reference_csv):
    code, stdout, stderr = run(capsys, [*SIM, "--out", "-"])
    assert code == 0
    assert csv_rows(stdout.encode()) == csv_rows(reference_csv)  # same rows as a file run
    assert "step metrics:" in stderr and "wrote standard output" in stderr  # not mixed in


def test_mpc_out_dash_writes_its_csv_to_stdout(capsys):
    code, stdout, stderr = run(capsys, ["mpc", "--t-final", "0.02", "--no-jit", "--out", "-"])
    assert code == 0
    rows = csv_rows(stdout.encode())
    assert rows[0] == ["t", "ref", "theta_load", "omega", "p_load", "q", "u", "solve_ms"]
    assert len(rows) == 1 + 11  # header, t = 0..0.02 s at 2 ms
    assert "wrote standard output" in stderr and "solve time per sample" in stderr


def test_out_dash_with_json_is_refused_naming_both(tmp_path, capsys):
    for args in (
        [*SIM, "--out", "-", "--json"],
        ["mpc", "--t-final", "0.1", "--out", "-", "--json"],
    ):
        code, stdout, stderr = run(capsys, args)
        assert code == 2 and stdout == ""
        assert "--out -" in stderr and "--json" in stderr


@pytest.mark.parametrize(
    "args",
    [
        ["tune", "--quick"],
        ["linearize", "--kp", "3"],
        ["export", "pd"],
        ["export", "mpc"],
        ["export", "fmu", "--kind", "plant"],
    ],
    ids=["tune", "linearize", "export-pd", "export-mpc", "export-fmu"],
)
def test_commands_that_do_not_write_one_text_file_refuse_dash(tmp_path, capsys, monkeypatch, args):
    monkeypatch.chdir(tmp_path)  # a folder named "-" would land here
    code, stdout, stderr = run(capsys, [*args, "--out", "-"])
    assert code == 2, stderr
    assert "--out -: standard output takes one text file" in stderr
    assert list(tmp_path.iterdir()) == []


# ----------------------------------------------------------------------------- symbolic links


def test_simulate_through_a_symlink_writes_its_target(tmp_path, capsys, reference_csv):
    target = tmp_path / "data" / "run.csv"
    target.parent.mkdir()
    target.write_text("old\n")
    link = tmp_path / "link.csv"
    link.symlink_to(target)
    assert run(capsys, [*SIM, "--out", link])[0] == 0
    assert link.is_symlink() and os.readlink(link) == str(target)
    assert target.read_bytes() == reference_csv
    assert leftovers(tmp_path) == leftovers(target.parent) == []


def test_a_dangling_symlink_gets_its_target_created(tmp_path):
    link = tmp_path / "link.json"
    link.symlink_to("made.json")  # relative, not there yet
    write_file(link, "{}\n")
    assert link.is_symlink() and (tmp_path / "made.json").read_text() == "{}\n"


def test_results_folder_through_a_symlink(tmp_path):
    target = tmp_path / "real"
    target.mkdir()
    (target / "stale.txt").write_text("from an earlier run")
    link = tmp_path / "results"
    link.symlink_to(target, target_is_directory=True)
    out = write_results(link, {"x": 1}, files={"note.txt": "hello"}, study="t")
    assert link.is_symlink() and os.readlink(link) == str(target)
    assert out == target.resolve()
    assert sorted(p.name for p in target.iterdir()) == ["note.txt", "summary.json"]
    assert read_summary(link)["x"] == 1
    assert leftovers(tmp_path) == []


# ----------------------------------------------------------------------------- modes


@pytest.mark.parametrize(("mask", "want"), [(0o022, 0o644), (0o077, 0o600), (0o002, 0o664)])
def test_a_new_file_gets_the_umask_mode(tmp_path, capsys, mask, want):
    with umask(mask):
        write_file(tmp_path / "a.txt", "text")
        write_file(tmp_path / "b.bin", b"\x00\x01")
        with open_output(tmp_path / "c.csv", newline="") as fh:
            fh.write("t\n")
        assert run(capsys, [*SIM, "--out", tmp_path / "d.csv"])[0] == 0
        write_report(Report("T", "sub", (Section("s", "S", (Text("x"),)),)), tmp_path)
    for name in ("a.txt", "b.bin", "c.csv", "d.csv", "report.html", "report.md"):
        assert mode(tmp_path / name) == want, name


def test_a_replaced_file_keeps_its_mode(tmp_path, capsys):
    path = tmp_path / "run.csv"
    path.write_text("old\n")
    path.chmod(0o640)
    with umask(0o077):
        assert run(capsys, [*SIM, "--out", path])[0] == 0
    assert mode(path) == 0o640 and path.read_text().startswith("t,ref,")
    path.chmod(0o604)
    with umask(0o022):
        write_file(path, "new\n")
    assert mode(path) == 0o604 and path.read_text() == "new\n"


@pytest.mark.parametrize(("mask", "folder", "file"), [(0o022, 0o755, 0o644), (0o077, 0o700, 0o600)])
def test_a_results_folder_gets_the_umask_mode(tmp_path, mask, folder, file):
    with umask(mask):
        out = write_results(tmp_path / "res", {"x": 1}, files={"a.csv": "t\n"}, study="t")
    assert mode(out) == folder
    assert {p.name: mode(p) for p in out.iterdir()} == {"summary.json": file, "a.csv": file}


def test_a_replaced_results_folder_keeps_its_mode(tmp_path):
    out = tmp_path / "res"
    out.mkdir(mode=0o750)
    out.chmod(0o750)
    with umask(0o022):
        write_results(out, {"x": 2}, study="t")
        with output_folder(tmp_path / "new") as tmp:
            (tmp / "f").write_text("x")
    assert mode(out) == 0o750 and read_summary(out)["x"] == 2
    assert mode(tmp_path / "new") == 0o755
    assert leftovers(tmp_path) == []


# ----------------------------------------------------------------------------- refusals


def test_only_empty_never_replaces_a_folder_that_filled_up(tmp_path):
    out = tmp_path / "c"
    out.mkdir()
    with pytest.raises(OSError), output_folder(out, only_empty=True) as tmp:
        (tmp / "new.c").write_text("int x;")
        (out / "mine.txt").write_text("appeared meanwhile")
    assert [p.name for p in out.iterdir()] == ["mine.txt"] and leftovers(tmp_path) == []
    (out / "mine.txt").unlink()
    with output_folder(out, only_empty=True) as tmp:
        (tmp / "new.c").write_text("int x;")
    assert [p.name for p in out.iterdir()] == ["new.c"]


def test_a_directory_at_a_file_path_is_refused(tmp_path, capsys):
    folder = tmp_path / "taken"
    folder.mkdir()
    with pytest.raises(IsADirectoryError, match="taken: is a directory"):
        write_file(folder, "x")
    with pytest.raises(IsADirectoryError, match="taken"):
        write_files(tmp_path, {"taken": "x", "other.txt": "y"})
    code, _, stderr = run(capsys, [*SIM, "--out", folder])
    assert code == 2 and f"--out {folder}: is a directory" in stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == ["taken"]  # nothing written
    assert list(folder.iterdir()) == []


def test_a_file_at_a_folder_path_is_refused(tmp_path):
    path = tmp_path / "res"
    path.write_text("keep me")
    with pytest.raises(NotADirectoryError, match="res: exists and is not a folder"):
        write_results(path, {"x": 1}, study="t")
    assert path.read_text() == "keep me" and leftovers(tmp_path) == []


def test_a_failed_write_leaves_the_old_file(tmp_path):
    path = tmp_path / "keep.txt"
    path.write_text("old")
    with pytest.raises(RuntimeError), open_output(path) as fh:
        fh.write("half")
        raise RuntimeError("the writer failed")
    with pytest.raises(TypeError):
        write_files(tmp_path, {"a.txt": "fine", "keep.txt": 3})  # type: ignore[dict-item]
    assert path.read_text() == "old" and not (tmp_path / "a.txt").exists()
    assert leftovers(tmp_path) == []


def test_null_device_is_still_a_character_device():
    """The suite writes nothing onto it (conftest checks again when the whole run ends)."""
    import stat as _stat

    assert _stat.S_ISCHR(os.stat(os.devnull).st_mode)
