"""Host-side unit tests of the vcan harness: no guest is booted here."""

from __future__ import annotations

import argparse
import os
import subprocess
from pathlib import Path

import pytest

from bevhil.cli import vcan_run
from bevhil.vcan import runner
from bevhil.vcan.runner import HarnessOptions, VcanHarnessError

ROOT = Path(__file__).resolve().parents[2]
VCAN_RUN = ROOT / "scripts" / "vcan-run"


# ---------------------------------------------------------------- arguments


def test_parse_args_defaults_and_separator():
    opts = runner.parse_args(["--", "sh", "-c", "exit 7"])
    assert opts == HarnessOptions(command=("sh", "-c", "exit 7"))
    assert opts.interfaces == ("vcan0",) and opts.mem == "2G" and opts.timeout is None


def test_parse_args_options_and_command_options_kept():
    opts = runner.parse_args(
        ["--interfaces", "vcan0, vcan1", "--timeout", "2.5", "--mem", "512M", "--",
         "pytest", "--timeout", "3", "--", "x"]
    )  # fmt: skip
    assert opts.interfaces == ("vcan0", "vcan1")
    assert opts.timeout == 2.5 and opts.mem == "512M"
    assert opts.command == ("pytest", "--timeout", "3", "--", "x")


@pytest.mark.parametrize(
    "argv, message",
    [
        ([], "command: expected a command after '--', but got none"),
        (["--"], "command: expected a command after '--', but got none"),
        (
            ["--interfaces", "vcan0,bad/name", "--", "true"],
            "--interfaces: expected names of 1 to 15 characters from [A-Za-z0-9_.-], "
            "but got 'bad/name'",
        ),
        (
            ["--interfaces", "vcan0,vcan0", "--", "true"],
            "--interfaces: expected distinct names, but got vcan0,vcan0",
        ),
        (["--interfaces", ",", "--", "true"], "--interfaces: expected at least one name, but got none"),
        (["--timeout", "0", "--", "true"], "--timeout: expected a number of seconds > 0, but got 0.0"),
        (["--mem", "2 GB", "--", "true"], "--mem: expected a size like 512M or 2G, but got '2 GB'"),
    ],
)
def test_parse_args_rejects_with_message(argv, message):
    with pytest.raises(VcanHarnessError) as info:
        runner.parse_args(argv)
    assert str(info.value) == message


def test_cli_subcommand_parses_like_the_launcher():
    parser = argparse.ArgumentParser(prog="bevhil")
    sub = parser.add_subparsers(dest="command")
    assert vcan_run.add_parser(sub).prog == "bevhil vcan-run"
    args = parser.parse_args(["vcan-run", "--interfaces", "vcan0,vcan1", "--", "sh", "-c", "x"])
    assert runner.options_from_args(args) == HarnessOptions(
        command=("sh", "-c", "x"), interfaces=("vcan0", "vcan1")
    )


# ---------------------------------------------------------------- environment


def test_guest_env_passes_all_but_host_session_variables():
    env = {
        "PATH": "/venv/bin:/usr/bin",
        "VIRTUAL_ENV": "/venv",
        "PYTHONPATH": "/src",
        "CI": "true",
        "HOME": "/root",
        "CAN_INTERFACE": "socketcan",
        "PWD": "/somewhere",
        "SSH_AUTH_SOCK": "/tmp/ssh-x/agent",
        "BASH_FUNC_f%%": "() { :; }",
    }
    passed = runner.guest_env(env)
    assert passed == {k: env[k] for k in ("PATH", "VIRTUAL_ENV", "PYTHONPATH", "CI", "HOME", "CAN_INTERFACE")}


def test_env_file_round_trips_through_bash(tmp_path):
    env = {
        "PLAIN": "x",
        "EMPTY": "",
        "QUOTES": "it's \"quoted\"",
        "SHELLY": "$HOME `id` $(id) \\ ; & | * ?",
        "NEWLINES": "line1\nline2\n",
        "UTF8": "Drehmoment ≤ 250 N·m",
    }
    path = tmp_path / "env.sh"
    runner.write_env_file(path, env)
    out = subprocess.run(
        ["env", "-i", "/bin/bash", "-c", f'. "{path}"; env -0'],
        capture_output=True,
        check=True,
    ).stdout
    got = dict(kv.split("=", 1) for kv in out.decode().split("\0") if kv)
    for key, value in env.items():
        assert got[key] == value


def test_write_job_files(tmp_path):
    opts = HarnessOptions(
        command=("sh", "-c", "echo 'a b'"),
        interfaces=("vcan0", "vcan1"),
        cwd=str(tmp_path),
        env={"PATH": "/usr/bin", "PWD": "/x"},
    )
    r, w = os.pipe()  # not ttys: no *.tty files
    try:
        init = runner.write_job(tmp_path, opts, w, w)
    finally:
        os.close(r)
        os.close(w)
    assert init == tmp_path / "init.sh" and os.access(init, os.X_OK)
    assert init.read_bytes() == runner.GUEST_INIT.read_bytes()
    assert (tmp_path / "argv").read_bytes() == b"sh\0-c\0echo 'a b'\0"
    assert (tmp_path / "cwd").read_text() == str(tmp_path)
    assert (tmp_path / "interfaces").read_text() == "vcan0\nvcan1\n"
    assert (tmp_path / "env.sh").read_text() == "export PATH=/usr/bin\n"
    assert (tmp_path / "ids").read_text().split()[0] == str(os.getuid())
    assert not (tmp_path / "stdout.tty").exists() and not (tmp_path / "stderr.tty").exists()


def test_job_base_avoids_paths_the_guest_shadows(monkeypatch):
    monkeypatch.setattr(runner.tempfile, "gettempdir", lambda: "/dev/shm")
    assert runner._job_base() == "/tmp"
    monkeypatch.setattr(runner.tempfile, "gettempdir", lambda: "/tmp/with space")
    assert runner._job_base() == "/tmp"
    monkeypatch.setattr(runner.tempfile, "gettempdir", lambda: "/var/tmp")
    assert runner._job_base() == "/var/tmp"


def test_uml_command_pins_last_cpu_and_ties_guest_to_caller(tmp_path):
    cmd = runner.uml_command(
        "/usr/bin/linux.uml", tmp_path, tmp_path / "init.sh", "1G", {"con0": 9, "con1": 5, "con2": 6}
    )
    if runner.shutil.which("setpriv"):
        assert cmd[1:3] == ["--pdeathsig", "TERM"]
    i = cmd.index("/bin/bash")
    assert cmd[i + 1 : i + 4] == ["-c", runner._GROUP_WRAPPER, "bevhil-vcan-guest"]
    taskset = runner.shutil.which("taskset")
    if taskset:
        i = cmd.index(taskset)
        assert cmd[i + 1 : i + 3] == ["-c", str(max(os.sched_getaffinity(0)))]
    tail = cmd[cmd.index("/usr/bin/linux.uml") :]
    assert tail[1:5] == ["mem=1G", "rootfstype=hostfs", "rw", f"init={tmp_path}/init.sh"]
    for word in ("con0=null,fd:9", "con1=null,fd:5", "con2=null,fd:6", f"uml_dir={tmp_path}/uml"):
        assert word in tail


# ---------------------------------------------------------------- no way to get vcan


def test_find_linux_uml_messages(tmp_path):
    with pytest.raises(VcanHarnessError) as info:
        runner.find_linux_uml("/nonexistent/linux.uml")
    assert str(info.value) == (
        "linux.uml (--linux-uml): expected an executable file, but '/nonexistent/linux.uml' is not one"
    )
    with pytest.raises(VcanHarnessError) as info:
        runner.find_linux_uml(env={"PATH": str(tmp_path), "BEVHIL_UML_PREFIX": str(tmp_path / "none")})
    assert str(info.value) == (
        "linux.uml: expected the user-mode Linux kernel on PATH, but it is not installed "
        "(Debian: apt-get install user-mode-linux kmod; or scripts/provision-uml)"
    )


def _fake_kernel(path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("#!/bin/sh\nexit 0\n")
    path.chmod(0o755)
    return path


def test_find_linux_uml_prefers_env_then_provisioned_then_path(tmp_path):
    on_path = _fake_kernel(tmp_path / "bin" / "linux.uml")
    prefix = tmp_path / "prefix"
    env = {"PATH": str(on_path.parent), "BEVHIL_UML_PREFIX": str(prefix)}
    assert runner.find_linux_uml(env=env) == str(on_path)
    provisioned = _fake_kernel(prefix / "7.2um1-x" / "usr" / "bin" / "linux.uml")
    (prefix / "current").symlink_to("7.2um1-x")
    assert runner.find_linux_uml(env=env) == str(prefix / "current" / "usr" / "bin" / "linux.uml")
    mine = _fake_kernel(tmp_path / "mine" / "linux.uml")
    assert runner.find_linux_uml(env=dict(env, BEVHIL_LINUX_UML=str(mine))) == str(mine)
    # Modules next to the kernel (symlinks resolved), or $BEVHIL_UML_MODULES.
    assert runner.find_modules(str(prefix / "current" / "usr" / "bin" / "linux.uml"), env) == (
        provisioned.parent.parent / "lib" / "uml" / "modules"
    )
    assert runner.find_modules("/usr/bin/linux.uml", env) == Path("/usr/lib/uml/modules")
    assert runner.find_modules("/x", dict(env, BEVHIL_UML_MODULES=str(tmp_path))) == tmp_path
    with pytest.raises(VcanHarnessError) as info:
        runner.find_modules("/x", dict(env, BEVHIL_UML_MODULES="/nonexistent"))
    assert str(info.value) == (
        "$BEVHIL_UML_MODULES: expected a directory of kernel modules, but '/nonexistent' is not one"
    )


def test_neither_native_nor_uml_says_why(monkeypatch, tmp_path):
    monkeypatch.setattr(runner, "setup_native", lambda names: "/sys/class/net/vcan0 does not exist")
    opts = HarnessOptions(command=("true",), env={"PATH": str(tmp_path), "BEVHIL_UML_PREFIX": str(tmp_path)})
    with pytest.raises(VcanHarnessError) as info:
        runner.run(opts)
    assert str(info.value) == (
        "vcan: expected either vcan in this kernel or user-mode Linux, but got neither: "
        "native: /sys/class/net/vcan0 does not exist; linux.uml: expected the user-mode Linux "
        "kernel on PATH, but it is not installed (Debian: apt-get install user-mode-linux kmod; "
        "or scripts/provision-uml)"
    )


def test_native_mode_only_says_why(monkeypatch):
    monkeypatch.setattr(runner, "setup_native", lambda names: "ip link add dev vcan0 type vcan: Error: "
                                                              "Unknown device type.")
    with pytest.raises(VcanHarnessError) as info:
        runner.run(HarnessOptions(command=("true",), mode="native"))
    assert str(info.value) == (
        "native vcan: expected vcan0 up, but ip link add dev vcan0 type vcan: Error: Unknown device type."
    )


def test_launcher_exits_125_with_the_reason():
    env = dict(os.environ, BEVHIL_LINUX_UML="/nonexistent/linux.uml")
    proc = subprocess.run(
        [str(VCAN_RUN), "--mode", "uml", "--", "true"], env=env, capture_output=True, text=True, timeout=60
    )
    assert proc.returncode == runner.EXIT_HARNESS
    assert proc.stdout == ""
    assert proc.stderr == (
        "vcan-run: error: linux.uml ($BEVHIL_LINUX_UML): expected an executable file, "
        "but '/nonexistent/linux.uml' is not one\n"
    )


def test_cli_run_exits_125_with_the_reason(capsys):
    parser = argparse.ArgumentParser(prog="bevhil")
    vcan_run.add_parser(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["vcan-run", "--mode", "uml", "--linux-uml", "/nonexistent/linux.uml", "--", "true"])
    assert vcan_run.run(args) == runner.EXIT_HARNESS
    assert capsys.readouterr().err == (
        "error: linux.uml (--linux-uml): expected an executable file, "
        "but '/nonexistent/linux.uml' is not one\n"
    )


def test_guest_that_dies_before_the_command_says_so_in_one_line(tmp_path):
    # A stand-in for linux.uml that "boots" (prints to its console) and dies before
    # the guest init started the command.
    fake = tmp_path / "linux.uml"
    fake.write_text("#!/bin/sh\necho 'booting'\necho 'Kernel panic - not syncing: test'\necho ' "
                    "[<6002d0ed>] x'\nexit 134\n")
    fake.chmod(0o755)
    opts = HarnessOptions(command=("true",), mode="uml", linux_uml=str(fake))
    with pytest.raises(VcanHarnessError) as info:
        runner.run(opts)
    assert str(info.value) == (
        f"guest: expected {fake} to boot and start the command, but it died first (exit "
        "status 134): Kernel panic - not syncing: test; the guest's console log says no "
        "more (--keep-job-dir keeps the whole console log)"
    )


# What Debian 12's and 13's UML print on a host CPU with AMX (docs/vcan.md).
AMX_CONSOLE = """\
Checking host MADV_REMOVE support...OK
Linux version 6.1.0 ...
userspace - ptrace set fp regs failed, errno = 14
Kernel panic - not syncing: Attempted to kill init! exitcode=0x0000000b
CPU: 0 PID: 1 Comm: init.sh Not tainted 6.1.176 #1
Stack:
 [<6002d0ed>] do_signal+0x24/0x12d
"""


def test_the_amx_crash_is_recognised_with_what_to_do(tmp_path):
    fake = tmp_path / "linux.uml"
    fake.write_text(f"#!/bin/sh\ncat <<'EOF'\n{AMX_CONSOLE}EOF\nexit 134\n")
    fake.chmod(0o755)
    with pytest.raises(VcanHarnessError) as info:
        runner.run(HarnessOptions(command=("true",), mode="uml", linux_uml=str(fake)))
    message = str(info.value)
    assert "\n" not in message
    assert message.startswith(
        f"guest: expected {fake} to boot and start the command, but it died first (exit status "
        "134): userspace - ptrace set fp regs failed, errno = 14 / Kernel panic - not syncing: "
        "Attempted to kill init! exitcode=0x0000000b; this kernel cannot run on this host's CPU"
    )
    assert "scripts/provision-uml" in message and "$BEVHIL_LINUX_UML" in message


def test_a_guest_that_never_boots_costs_the_boot_timeout_not_the_timeout(tmp_path):
    # A stand-in that hangs at "boot": without --boot-timeout it would hold the
    # harness for the whole --timeout (a test group's length).
    fake = tmp_path / "linux.uml"
    fake.write_text("#!/bin/sh\necho 'Calibrating delay loop...'\nexec sleep 300\n")
    fake.chmod(0o755)
    opts = HarnessOptions(command=("true",), mode="uml", linux_uml=str(fake), timeout=600, boot_timeout=1.0)
    with pytest.raises(VcanHarnessError) as info:
        runner.run(opts)
    assert str(info.value) == (
        f"guest: expected {fake} to start the command within 1 s (--boot-timeout), but it "
        "had not; killed it. Console: Calibrating delay loop... (--keep-job-dir keeps the "
        "whole console log)"
    )
    out = subprocess.run(["pgrep", "-f", f"{fake}"], capture_output=True, text=True)
    assert out.stdout == "", "the hung stand-in was not killed"


def test_the_guest_gets_the_kernel_module_tree(tmp_path):
    # The job directory names the module tree the guest init loads vcan from.
    modules = tmp_path / "mods"
    job = tmp_path / "job"
    job.mkdir()
    runner.write_job(job, HarnessOptions(command=("true",)), 1, 2, modules)
    assert (job / "modules").read_bytes() == os.fsencode(str(modules))


def test_guest_init_error_is_reported(tmp_path):
    # A stand-in whose "guest init" fails the way uml_init.sh reports it.
    fake = tmp_path / "linux.uml"
    fake.write_text(
        "#!/bin/sh\nfor a; do case $a in init=*) job=${a#init=}; job=${job%/init.sh};; esac; done\n"
        "echo 'kernel module /x/vcan.ko: expected a file, but it does not exist' > \"$job/init-error\"\n"
    )
    fake.chmod(0o755)
    with pytest.raises(VcanHarnessError) as info:
        runner.run(HarnessOptions(command=("true",), mode="uml", linux_uml=str(fake)))
    assert str(info.value) == (
        "guest init: expected vcan up and the command started, but got: "
        "kernel module /x/vcan.ko: expected a file, but it does not exist"
    )
