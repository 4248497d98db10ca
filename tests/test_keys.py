"""Keys and their freshness state: key files made 0600 and opened only when they are a
user's own regular file; no key in any child's environment; per-role key files that hold
only what a role needs; freshness state that fails closed; a key on one side only is a
one-line error, never a silent fallback."""

from __future__ import annotations

import json
import os
import stat
import subprocess
import sys
import time
from pathlib import Path

import pytest
from rhc_hil.bus.connect import free_port, start_fallback_server
from rhc_hil.bus.keys import (
    FreshnessStore,
    KeyFileError,
    StateError,
    create_key_state,
    load_keyring,
    role_file_path,
    write_new_key,
    write_role_keys,
)
from rhc_hil.bus.protocol import role_streams
from rhc_hil.bus.secoc import Keyring, key_id

from tests.hil_helpers import rhc_hil

KEY = bytes(range(16))


def _cli(*argv: str, **env) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "rhc_hil.cli", *argv], capture_output=True, text=True, timeout=120,
                          env={**os.environ, **env})


@pytest.fixture(autouse=True)
def state(tmp_path, monkeypatch) -> Path:
    monkeypatch.setenv("RHC_HIL_STATE_DIR", str(tmp_path / "state"))
    monkeypatch.delenv("RHC_HIL_KEY_FILE", raising=False)
    monkeypatch.delenv("RHC_HIL_KEY", raising=False)
    return tmp_path / "state"


def children_of(parent: int) -> list[int]:
    """The live processes whose parent is `parent`."""
    found = []
    for entry in Path("/proc").iterdir():
        try:
            status = (entry / "status").read_text() if entry.name.isdigit() else ""
        except OSError:
            continue
        if f"\nPPid:\t{parent}\n" in status:
            found.append(int(entry.name))
    return found


def _one_line_error(proc: subprocess.CompletedProcess, *words: str) -> None:
    assert proc.returncode == 2 and proc.stderr.count("\n") == 1, proc.stderr
    assert "Traceback" not in proc.stderr and all(w in proc.stderr for w in words), proc.stderr


# ----- key files -------------------------------------------------------------------------
def test_keygen_makes_a_private_key_and_its_state_and_never_overwrites_one(tmp_path, state):
    path = tmp_path / "k"
    made = _cli("keygen", "--out", str(path))
    assert made.returncode == 0 and "key id" in made.stdout
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
    keyring = load_keyring(str(path))
    assert keyring.is_master and (state / f"key-{keyring.key_id}" / "key.json").exists()
    _one_line_error(_cli("keygen", "--out", str(path)), "exists")


def test_force_replaces_a_link_and_never_writes_through_it(tmp_path):
    target = tmp_path / "precious"
    target.write_text("do not touch\n")
    link = tmp_path / "k"
    link.symlink_to(target)
    _one_line_error(_cli("keygen", "--out", str(link)), "exists")
    assert _cli("keygen", "--out", str(link), "--force").returncode == 0
    assert target.read_text() == "do not touch\n"
    assert not link.is_symlink() and load_keyring(str(link)).is_master


@pytest.mark.parametrize("mode", [0o644, 0o640, 0o604, 0o700])
def test_a_key_others_can_read_is_refused_in_one_line(tmp_path, mode):
    path = tmp_path / "k"
    write_new_key(str(path))
    path.chmod(mode)
    _one_line_error(_cli("run", "--key", str(path), "--duration", "1", "--out", str(tmp_path / "o")),
                    f"mode {mode:04o}", "chmod 600")


def test_a_link_to_a_key_a_foreign_key_and_a_fifo_are_refused(tmp_path):
    real = tmp_path / "real"
    write_new_key(str(real))
    link = tmp_path / "link"
    link.symlink_to(real)
    with pytest.raises(KeyFileError, match="symbolic link"):
        load_keyring(str(link))
    os.chown(real, 65534, 65534)  # another user's 0600 key
    with pytest.raises(KeyFileError, match="belongs to uid 65534"):
        load_keyring(str(real))
    fifo = tmp_path / "fifo"
    os.mkfifo(fifo, 0o600)
    with pytest.raises(KeyFileError, match="not a regular file"):
        load_keyring(str(fifo))  # opened without blocking, then refused
    _one_line_error(_cli("firmware", "--key", str(link)), "symbolic link")


@pytest.mark.parametrize("text", ["", "zz" * 16, "00" * 15, "00" * 17, '{"format": "other"}'])
def test_a_malformed_key_is_refused(tmp_path, text):
    path = tmp_path / "k"
    path.write_text(text)
    path.chmod(0o600)
    with pytest.raises(KeyFileError):
        load_keyring(str(path))
    assert _cli("firmware", "--key", str(path)).returncode == 2


def test_a_key_comes_from_a_file_the_environment_names_and_never_from_the_environment_itself(tmp_path,
                                                                                             monkeypatch):
    assert load_keyring(None) is None  # unauthenticated
    path = tmp_path / "k"
    write_new_key(str(path))
    monkeypatch.setenv("RHC_HIL_KEY_FILE", str(path))
    assert load_keyring(None).key_id == load_keyring(str(path)).key_id
    monkeypatch.setenv("RHC_HIL_KEY", "ab" * 16)
    with pytest.raises(KeyFileError, match="RHC_HIL_KEY_FILE"):
        load_keyring(None)
    _one_line_error(_cli("controller", "--no-telemetry", RHC_HIL_KEY="ab" * 16), "RHC_HIL_KEY_FILE")


def test_role_files_hold_only_the_streams_of_their_role_and_node(tmp_path):
    written = write_role_keys(KEY, str(tmp_path / "roles"), [1, 2])
    assert len(written) == 6 and all(stat.S_IMODE(p.stat().st_mode) == 0o600 for p in written)
    for role in ("Controller", "Firmware", "Operator"):
        content = json.loads(role_file_path(tmp_path / "roles", role, 2).read_text())
        send, verify = role_streams(role)
        assert sorted(content["keys"]) == sorted(f"{r}/{m}/node2" for r, m in send | verify)
        assert content["key_id"] == key_id(KEY) and content["role"] == role
        keyring = load_keyring(str(role_file_path(tmp_path / "roles", role, 2)))
        master = Keyring.from_master(KEY)
        assert all(keyring.key(r, m, 2) == master.key(r, m, 2) for r, m in send | verify)
    controller = json.loads(role_file_path(tmp_path / "roles", "Controller", 1).read_text())
    assert not any(name.startswith("Operator/") for name in controller["keys"])  # it cannot lift a stop
    # a role file given to the wrong process, or for another node, is a one-line error
    create_key_state(key_id(KEY))
    _one_line_error(_cli("firmware", "--key", str(role_file_path(tmp_path / "roles", "Controller", 1))),
                    "controller's, not the firmware's")
    _one_line_error(_cli("firmware", "--node", "3", "--key", str(role_file_path(tmp_path / "roles", "Firmware", 1))),
                    "node3")


# ----- freshness state ---------------------------------------------------------------------
def test_each_start_is_a_new_epoch_persisted_before_use(tmp_path):
    create_key_state(key_id(KEY))
    store = FreshnessStore(key_id(KEY), 1, "Controller")
    store.open()
    assert [store.next_epoch() for _ in range(3)] == [0, 1, 2]
    again = FreshnessStore(key_id(KEY), 1, "Controller")
    again.open()
    assert again.next_epoch() == 3
    first = store.reserve_latches(16)
    assert 1 <= first <= 65535 and again.reserve_latches(16) == first + 16


def test_missing_state_fails_closed_unless_new_state_is_asked_for(tmp_path, state):
    key = tmp_path / "k"
    identity = write_new_key(str(key))
    store = FreshnessStore(identity, 1, "Firmware")
    store.open()
    store.next_epoch()
    store.paths["receive"].unlink()  # what the drive verified, deleted
    with pytest.raises(StateError, match="receiving freshness state .* is gone"):
        FreshnessStore(identity, 1, "Firmware").open()
    _one_line_error(_cli("firmware", "--key", str(key), "--no-telemetry"), "gone", "--new-state")
    store.paths["send"].unlink()  # and what it sent with
    _one_line_error(_cli("firmware", "--key", str(key), "--no-telemetry"), "sending", "new key")
    # a key with no state here at all (made elsewhere, or every state deleted)
    elsewhere = tmp_path / "elsewhere"
    elsewhere.write_text(bytes(range(16, 32)).hex() + "\n")
    elsewhere.chmod(0o600)
    _one_line_error(_cli("controller", "--key", str(elsewhere), "--no-telemetry"), "no freshness state", "keygen")
    fresh = FreshnessStore(key_id(bytes(range(16, 32))), 1, "Controller")
    fresh.open(new_state=True)
    assert fresh.next_epoch() == 0


def test_state_that_cannot_be_written_at_start_is_one_line(tmp_path):
    key = tmp_path / "k"
    write_new_key(str(key))
    blocker = tmp_path / "file"
    blocker.write_text("")
    _one_line_error(_cli("firmware", "--key", str(key), "--new-state", "--no-telemetry",
                         RHC_HIL_STATE_DIR=str(blocker / "state")), "freshness state")


# ----- over a real bus ---------------------------------------------------------------------
@pytest.mark.slow
def test_no_child_of_a_run_holds_a_key_but_in_a_file_of_its_own_role(tmp_path, monkeypatch):
    """A keyed run with a gateway and a bus recorder, its key also named in the environment:
    each child's environment (read from /proc) holds no key, and only the drive and the
    controller are given one, each its own role's file, which is gone after the run."""
    key = tmp_path / "k"
    write_new_key(str(key))
    monkeypatch.setenv("RHC_HIL_KEY_FILE", str(key))
    out = tmp_path / "run"
    run = rhc_hil("run", "--duration", "3", "--delay", "0", "--no-telemetry", "--out", str(out),
                  "--gateway", "--fwd-delay 0.01", "--record-bus", str(tmp_path / "bus.log"),
                  stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    seen: dict[int, tuple[str, dict]] = {}
    try:
        deadline = time.monotonic() + 60
        while run.poll() is None and time.monotonic() < deadline:
            for pid in children_of(run.pid):
                try:
                    cmdline = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
                    environ = Path(f"/proc/{pid}/environ").read_bytes().split(b"\0")
                except OSError:
                    continue
                seen[pid] = ([a.decode() for a in cmdline if a],
                             dict(e.decode().partition("=")[::2] for e in environ if e))
            time.sleep(0.3)
        _, err = run.communicate(timeout=60)
    finally:
        if run.poll() is None:
            run.kill()
    assert run.returncode == 0, err
    # each child by what it runs: python -m MODULE [SUBCOMMAND ...]
    kinds = {argv[3] if argv[2] == "rhc_hil.cli" else argv[2]: (argv, env) for argv, env in seen.values()
             if len(argv) > 3 and argv[1] == "-m"}
    assert {"firmware", "controller", "inject", "record-bus", "rhc_hil.sentinel",
            "rhc_hil.bus.wire_server"} <= set(kinds), kinds.keys()
    for kind, (argv, env) in kinds.items():
        assert not {"RHC_HIL_KEY_FILE", "RHC_HIL_KEY"} & set(env), kind
        assert str(key) not in " ".join(argv), kind  # the master key file goes to no child
        given = argv[argv.index("--key") + 1] if "--key" in argv else None
        if kind in ("firmware", "controller"):
            assert given and Path(given).name == f"node1-{kind}.key" and not Path(given).exists()  # removed
        else:
            assert given is None, kind


@pytest.mark.slow
def test_a_drive_whose_state_cannot_be_written_mid_run_takes_every_move_and_says_so(tmp_path, state):
    """A keyed drive, and this test as its controller: after ten moves the key's state folder
    is swapped for a file, so every later write of the drive's state fails. The receive
    thread goes on (every move verifies), the failures are counted and said once, and
    firmware.json is still written at the end."""
    import signal

    from rhc_hil.bus.connect import open_bus
    from rhc_hil.bus.keys import Security
    from rhc_hil.bus.protocol import Encoder, wrapped_time

    from tests.hil_helpers import drive_on_its_own_bus

    key = tmp_path / "k"
    identity = write_new_key(str(key))
    folder = state / f"key-{identity}"
    moves = 30
    with drive_on_its_own_bus("--key", str(key), "--watchdog", "30", "--no-telemetry",
                              "--out", str(tmp_path / "fw")) as (firmware, channel):
        encoder = Encoder(1, Security(load_keyring(str(key)), 1, "Controller", frozenset()).authenticator)
        bus = open_bus("remote", channel)
        try:
            for plan in range(moves):
                if plan == 10:
                    folder.rename(folder.with_name(folder.name + ".away"))
                    folder.write_text("")  # a file where the folder was: each write of the state fails
                now = time.monotonic()
                for frame in encoder.frames("WheelCmd", now, Plan=plan % 16, Remaining=0, LeftSpeed=1.0,
                                            RightSpeed=1.0, ActAt=wrapped_time(now)):
                    bus.send(frame)
                time.sleep(0.1)
            time.sleep(1.5)  # the drive saves its state once a second
        finally:
            bus.shutdown()
        firmware.send_signal(signal.SIGTERM)
        out, err = firmware.communicate(timeout=60)
    assert firmware.returncode == 0, err
    report = json.loads((tmp_path / "fw" / "firmware.json").read_text())
    assert report["authentication"]["verified"]["WheelCmd"] == moves
    assert report["authentication"]["state_errors"] >= 2  # mid-run, and at the end
    assert out.count("the freshness state could not be written") == 1, out


@pytest.mark.slow
def test_a_controller_that_lost_its_sending_state_is_refused_and_the_drive_says_why(tmp_path, state):
    """A controller whose sending state is gone refuses to start; started anyway with
    --new-state, it repeats freshness values from epoch 0, which the drive has seen: every
    frame of it is refused (its ClearErrors too), the drive says what that means, and the
    controller gives up in one line."""
    port = free_port()
    server = start_fallback_server(port)
    key = tmp_path / "k"
    identity = write_new_key(str(key))
    bus = ["--interface", "remote", "--channel", f"127.0.0.1:{port}", "--key", str(key), "--no-telemetry"]
    firmware = rhc_hil("firmware", *bus, "--out", str(tmp_path / "fw"), stdout=subprocess.PIPE, text=True)
    try:
        for _ in range(2):  # two starts: epochs 0 and 1 verified at the drive
            first = rhc_hil("controller", *bus, "--duration", "1", stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
            assert first.wait(timeout=120) == 0, first.stderr.read()
        (state / f"key-{identity}" / "node1-controller.send.json").unlink()
        _one_line_error(_cli("controller", *bus), "sending freshness state", "new key")
        lost = subprocess.run([sys.executable, "-m", "rhc_hil.cli", "controller", *bus, "--new-state",
                               "--heartbeat-timeout", "3"], capture_output=True, text=True, timeout=120)
    finally:
        firmware.terminate()
        said, _ = firmware.communicate(timeout=30)
        server.terminate()
        server.wait(timeout=10)
    # the drive in FAULT since the last controller left, and none of this one's ClearErrors taken
    assert lost.returncode == 2 and "stayed FAULT" in lost.stdout and "freshness state was lost" in lost.stdout
    hint = [line for line in said.splitlines() if "older than its epoch" in line]
    assert len(hint) == 1 and "controller's freshness state was lost" in hint[0] and "new key" in hint[0], said


@pytest.mark.slow
@pytest.mark.parametrize("keyed_side", ["firmware", "controller"])
def test_a_key_on_one_side_only_is_a_one_line_error(tmp_path, keyed_side):
    key = tmp_path / "k"
    assert _cli("keygen", "--out", str(key)).returncode == 0
    port = free_port()
    server = start_fallback_server(port)
    bus = ["--interface", "remote", "--channel", f"127.0.0.1:{port}"]
    firmware = rhc_hil("firmware", *bus, "--no-telemetry", *(["--key", str(key)] if keyed_side == "firmware" else []),
                       stdout=subprocess.PIPE, text=True)
    try:
        controller = subprocess.run([sys.executable, "-m", "rhc_hil.cli", "controller", *bus, "--no-telemetry",
                                     "--heartbeat-timeout", "20",
                                     *(["--key", str(key)] if keyed_side == "controller" else [])],
                                    capture_output=True, text=True, timeout=120)
    finally:
        for proc in (firmware, server):
            proc.terminate()
            proc.wait(timeout=20)
    errors = [line for line in controller.stdout.splitlines() if "error" in line]
    assert controller.returncode == 2 and len(errors) == 1, controller.stdout
    expected = "this controller has no --key" if keyed_side == "firmware" else "without authenticators"
    assert expected in errors[0]
