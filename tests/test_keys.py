"""Keys and their setting on each side: made 0600, refused when others can read them, and a
key on one side only is a one-line error, never a silent fallback."""

from __future__ import annotations

import os
import stat
import subprocess
import sys

import pytest
from rhc_hil.bus.connect import free_port, start_fallback_server
from rhc_hil.bus.keys import FreshnessStore, KeyFileError, load_key

from tests.hil_helpers import rhc_hil


def _cli(*argv: str, **env) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "rhc_hil.cli", *argv], capture_output=True, text=True, timeout=120,
                          env={**os.environ, **env})


def test_keygen_makes_a_private_key_and_never_overwrites_one(tmp_path):
    path = tmp_path / "k"
    made = _cli("keygen", "--out", str(path))
    assert made.returncode == 0 and "key id" in made.stdout
    assert stat.S_IMODE(path.stat().st_mode) == 0o600 and len(load_key(str(path))) == 16
    again = _cli("keygen", "--out", str(path))
    assert again.returncode == 2 and again.stderr.count("\n") == 1 and "exists" in again.stderr


@pytest.mark.parametrize("mode", [0o644, 0o640, 0o604])
def test_a_key_others_can_read_is_refused_in_one_line(tmp_path, mode):
    path = tmp_path / "k"
    path.write_text("00" * 16 + "\n")
    path.chmod(mode)
    proc = _cli("run", "--key", str(path), "--duration", "1", "--out", str(tmp_path / "o"))
    assert proc.returncode == 2 and proc.stderr.count("\n") == 1
    assert f"mode {mode:04o}" in proc.stderr and "chmod 600" in proc.stderr and "Traceback" not in proc.stderr


@pytest.mark.parametrize("text", ["", "zz" * 16, "00" * 15, "00" * 17])
def test_a_malformed_key_is_refused(tmp_path, text):
    path = tmp_path / "k"
    path.write_text(text)
    path.chmod(0o600)
    with pytest.raises(KeyFileError):
        load_key(str(path))
    assert _cli("firmware", "--key", str(path)).returncode == 2


def test_the_key_may_come_from_the_environment_and_each_start_is_a_new_epoch(tmp_path, monkeypatch):
    monkeypatch.delenv("RHC_HIL_KEY", raising=False)
    assert load_key(None) is None  # unauthenticated
    monkeypatch.setenv("RHC_HIL_KEY", "ab" * 16)
    master = load_key(None)
    assert master == bytes([0xAB] * 16)
    store = FreshnessStore(master, 1, "Controller", tmp_path)
    assert [store.next_epoch() for _ in range(3)] == [0, 1, 2]
    assert FreshnessStore(master, 1, "Controller", tmp_path).next_epoch() == 3  # persisted


@pytest.mark.slow
@pytest.mark.parametrize("keyed_side", ["firmware", "controller"])
def test_a_key_on_one_side_only_is_a_one_line_error(tmp_path, keyed_side):
    key = tmp_path / "k"
    assert _cli("keygen", "--out", str(key)).returncode == 0
    port = free_port()
    server = start_fallback_server(port)
    bus = ["--interface", "remote", "--channel", f"127.0.0.1:{port}"]
    env = {**os.environ, "RHC_HIL_STATE_DIR": str(tmp_path / "state")}
    firmware = rhc_hil("firmware", *bus, "--no-telemetry", *(["--key", str(key)] if keyed_side == "firmware" else []),
                       env=env, stdout=subprocess.PIPE, text=True)
    try:
        controller = subprocess.run([sys.executable, "-m", "rhc_hil.cli", "controller", *bus, "--no-telemetry",
                                     "--heartbeat-timeout", "20",
                                     *(["--key", str(key)] if keyed_side == "controller" else [])],
                                    capture_output=True, text=True, timeout=120, env=env)
    finally:
        for proc in (firmware, server):
            proc.terminate()
            proc.wait(timeout=20)
    errors = [line for line in controller.stdout.splitlines() if "error" in line]
    assert controller.returncode == 2 and len(errors) == 1, controller.stdout
    expected = "this controller has no --key" if keyed_side == "firmware" else "without authenticators"
    assert expected in errors[0]
