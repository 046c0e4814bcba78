"""The build lock of the on-disk caches: a second builder waits for the first."""

from __future__ import annotations

import subprocess
import sys
import time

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
