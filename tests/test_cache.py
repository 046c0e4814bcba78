"""The on-disk caches: a second builder waits for the first; compiled objects by content."""

from __future__ import annotations

import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

from ehopt.cache import build_lock, fcntl, jit_cache_dir

WAITER = """
import sys, time
from ehopt.cache import build_lock
with build_lock(sys.argv[1]):
    print(time.time())
"""


@pytest.mark.skipif(fcntl is None, reason="no fcntl: the lock is a no-op")
def test_a_second_process_waits_for_the_holder(tmp_path):
    target = tmp_path / "lib.so"
    with build_lock(target):
        waiter = subprocess.Popen(
            [sys.executable, "-c", WAITER, str(target)], stdout=subprocess.PIPE, text=True
        )
        time.sleep(1.0)
        assert waiter.poll() is None  # still waiting for the lock
        released = time.time()
    out, _ = waiter.communicate(timeout=60)
    assert waiter.returncode == 0
    assert float(out) >= released  # it entered only after the holder left
    assert (tmp_path / "lib.so.lock").is_file() and not target.exists()


def test_cache_dir_follows_the_environment(monkeypatch, tmp_path):
    monkeypatch.setenv("EHOPT_CACHE", str(tmp_path / "c"))
    assert jit_cache_dir() == tmp_path / "c" / "jit"
    monkeypatch.delenv("EHOPT_CACHE")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "x"))
    assert jit_cache_dir() == tmp_path / "x" / "ehopt" / "jit"


MAKEFILE = """CC = gcc
all: libx.so
%.o: %.c x.h
\t$(CC) -std=c99 -O2 -fPIC $(EXTRA_CFLAGS) -c -o $@ $<
libx.so: a.o
\t$(CC) -shared -o $@ a.o
"""


def _folder(path, body: str, header: str = "#define K 2\n"):
    path.mkdir()
    (path / "Makefile").write_text(MAKEFILE)
    (path / "x.h").write_text(header)
    (path / "a.c").write_text(f'#include "x.h"\nint f(void) {{ return {body}; }}\n')
    return path


@pytest.mark.skipif(
    shutil.which("gcc") is None or shutil.which("make") is None, reason="no gcc/make"
)
def test_make_reuses_the_object_of_identical_sources_only(tmp_path, monkeypatch):
    """An object is stored after a successful make and put in place for the same sources,
    flags and headers (make then only links); any other source, header or flag compiles."""
    from ehopt.export.cbuild import cached_objects, object_cache_dir, store_objects

    monkeypatch.setenv("EHOPT_CACHE", str(tmp_path / "cache"))

    def make(folder, *args):
        pending = cached_objects(folder, args)
        done = subprocess.run(["make", "-C", str(folder), *args], capture_output=True, text=True)
        assert done.returncode == 0, done.stderr
        store_objects(pending)
        return pending, done.stdout

    pending, out = make(_folder(tmp_path / "one", "K"))
    assert [p.name for p, _ in pending] == ["a.o"] and " -c " in out  # compiled, stored
    assert [p.name for p in object_cache_dir().iterdir()] == [pending[0][1].name]
    pending, out = make(_folder(tmp_path / "two", "K"))
    assert pending == [] and " -c " not in out and "-shared" in out  # linked only
    assert (tmp_path / "two" / "a.o").read_bytes() == (tmp_path / "one" / "a.o").read_bytes()
    for folder, args in (
        (_folder(tmp_path / "src", "K + 1"), ()),
        (_folder(tmp_path / "hdr", "K", "#define K 3\n"), ()),
        (_folder(tmp_path / "flag", "K"), ("EXTRA_CFLAGS=-DX",)),
    ):
        pending, out = make(folder, *args)
        assert len(pending) == 1 and " -c " in out, folder.name
    assert len(list(object_cache_dir().iterdir())) == 4  # no temporary file left


@pytest.mark.skipif(shutil.which("gcc") is None or shutil.which("sh") is None, reason="no gcc/sh")
def test_the_jit_compiler_compiles_a_source_once(tmp_path, monkeypatch):
    """CasADi's jit command (`jit_compiler`): the second compile of the same source with
    the same arguments copies the stored object; another source or flag compiles."""
    from ehopt.cache import jit_compiler, jit_name

    monkeypatch.setenv("EHOPT_CACHE", str(tmp_path / "cache"))
    log = tmp_path / "calls"
    cc = tmp_path / "cc"
    cc.write_text(f'#!/bin/sh\necho "$@" >> {log}\nexec gcc "$@"\n')
    cc.chmod(0o755)
    command, lead = jit_compiler(str(cc))
    assert Path(command).parent == jit_cache_dir() / "cc" and lead[0] == str(cc)
    monkeypatch.chdir(tmp_path)

    def compile_(body: str, out: str, *flags: str) -> bytes:
        Path("j.c").write_text(f"int f(void) {{ return {body}; }}\n")
        cmd = [command, *lead, "-O1", *flags, "-fPIC", "-c", "j.c", "-o", str(tmp_path / out)]
        subprocess.run(cmd, check=True)
        return (tmp_path / out).read_bytes()

    first = compile_("1", "a.o")
    assert compile_("1", "b.o") == first and len(log.read_text().splitlines()) == 1
    compile_("2", "c.o")
    compile_("1", "d.o", "-DX")
    assert len(log.read_text().splitlines()) == 3
    assert not [p for p in (jit_cache_dir() / "cc").iterdir() if p.name.startswith(".")]
    assert jit_name("p", "code") == jit_name("p", "code") != jit_name("p", "other")
    assert jit_name("p", None) != jit_name("p", None)
