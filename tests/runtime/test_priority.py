"""Role priorities (runtime.priority): real-time commands in SCHED_RR, observers niced, set when
the command opens its session, restored when it returns; bad values named; the fallback."""

from __future__ import annotations

import os
import signal
import subprocess
import sys

import pytest
from conftest import free_port, wait_until

from atugv_cli import build_parser, main
from planner.errors import BadInput
from runtime import priority
from runtime.priority import PrioritySettings, role
from runtime.zenoh_bridge import open_session, peer_settings

REALTIME = ("stream", "goto", "abort", "agent", "sim", "demo", "gateway")
OBSERVERS = ("view", "record")
RR = os.SCHED_RR


def _policy(tid: int) -> int:
    return os.sched_getscheduler(tid) & ~os.SCHED_RESET_ON_FORK


def _threads(pid: int) -> list[int]:
    return [int(t) for t in os.listdir(f"/proc/{pid}/task")]


def _argv(cmd: str) -> list[str]:
    return {"stream": ["stream", "p.json"], "goto": ["goto", "p.json"], "agent": ["agent", "--cell", "1"],
            "gateway": ["gateway", "--emulate"], "record": ["record", "-o", "x.mcap"]}.get(cmd, [cmd])


def test_every_command_has_its_roles_defaults():
    d = PrioritySettings()
    for cmd in REALTIME:
        args = build_parser().parse_args(_argv(cmd))
        assert (args.rt_priority, args.nice) == (d.realtime_priority, d.realtime_nice), cmd
    for cmd in OBSERVERS:
        args = build_parser().parse_args(_argv(cmd))
        assert args.nice == d.observer_nice and not hasattr(args, "rt_priority"), cmd
    args = build_parser().parse_args(["serve"])  # the demo starts it: not in a real-time class; its workers --worker-nice
    assert args.nice == d.service_nice and not hasattr(args, "rt_priority")


@pytest.mark.parametrize("flags, match", [
    (["--nice", "25"], r"--nice: must be an integer in -20\.\.19, got 25"),
    (["--rt-priority", "100"], r"--rt-priority: must be an integer in 0\.\.99 \(0: niceness only\), got 100"),
])
def test_bad_values_are_one_line_exit_2(flags, match, capsys):
    assert main(["abort", *flags]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and __import__("re").search(match, err), err


@pytest.mark.parametrize("field, value", [("realtime_priority", -1), ("realtime_nice", -21), ("observer_nice", True)])
def test_settings_reject_bad_values(field, value):
    with pytest.raises(BadInput, match="must be an integer"):
        PrioritySettings(**{field: value})


@pytest.mark.skipif(os.geteuid() != 0, reason="SCHED_RR and negative niceness need root here")
def test_a_role_applies_when_the_session_opens_and_is_restored():
    before = priority.current()
    with role(10, -10):
        assert priority.current() == before  # nothing before the command opens its session
        with open_session(peer_settings(listen=[f"tcp/127.0.0.1:{free_port()}"])):
            assert {_policy(t) for t in _threads(os.getpid())} == {RR}  # every thread, Zenoh's too
    assert priority.current() == before and {_policy(t) for t in _threads(os.getpid())} == {before[0]}


def test_without_permission_it_falls_back_to_niceness_and_says_so(monkeypatch, caplog):
    real = os.sched_setscheduler

    def refuse(tid, policy, param):  # as for a user without CAP_SYS_NICE: the normal class only
        if policy != os.SCHED_OTHER:
            raise PermissionError("not permitted")
        return real(tid, policy, param)

    monkeypatch.setattr(os, "sched_setscheduler", refuse)
    nice0 = os.getpriority(os.PRIO_PROCESS, 0)
    target = min(19, nice0 + 1)  # raising the niceness is always allowed
    with role(10, target), caplog.at_level("WARNING", logger="atugv.priority"):
        priority.apply_pending()
        assert os.getpriority(os.PRIO_PROCESS, 0) == target
    assert "cannot run in SCHED_RR 10" in caplog.text and f"running at nice {target}" in caplog.text
    if os.geteuid() == 0:
        assert os.getpriority(os.PRIO_PROCESS, 0) == nice0  # restored (an unprivileged process cannot lower it again)


def _class_of_this_process():
    return _policy(0), os.getpriority(os.PRIO_PROCESS, 0)


@pytest.mark.skipif(os.geteuid() != 0, reason="SCHED_RR needs root here")
def test_a_solver_worker_started_by_a_real_time_process_runs_in_the_normal_class():
    """A streamer's replanner (and the demo's service) is started by a real-time process and would
    inherit its class: its worker drops it (``worker_init``) and takes its niceness."""
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    from runtime.service.worker import worker_init

    with role(10, -10), open_session(peer_settings(listen=[f"tcp/127.0.0.1:{free_port()}"])):
        assert _policy(0) == RR
        with ProcessPoolExecutor(1, mp_context=mp.get_context("spawn"), initializer=worker_init, initargs=(None, None, 0, 10)) as pool:
            assert pool.submit(_class_of_this_process).result(timeout=120) == (os.SCHED_OTHER, 10)


@pytest.mark.slow
@pytest.mark.timeout(60)
@pytest.mark.skipif(os.geteuid() != 0, reason="SCHED_RR needs root here")
def test_agent_and_recorder_processes_run_in_their_roles(tmp_path):
    """``atugv agent`` (real time) in SCHED_RR on every thread; ``atugv record`` (observer) at
    nice 10 in the normal class."""
    ep = f"tcp/127.0.0.1:{free_port()}"
    procs = []
    with open_session(peer_settings(listen=[ep])):
        try:
            for argv in (["agent", "--cell", "1", "--connect", ep], ["record", "-o", str(tmp_path / "r.mcap"), "--connect", ep]):
                procs.append(subprocess.Popen([sys.executable, "-m", "atugv_cli", *argv], stderr=subprocess.PIPE, text=True))
            agent, record = procs
            for proc, word in ((agent, "ready"), (record, "recording")):
                while word not in (line := proc.stderr.readline()):
                    assert line, f"exited before '{word}'"
            wait_until(lambda: len(_threads(agent.pid)) > 3, 10, "the agent's threads")
            assert {_policy(t) for t in _threads(agent.pid)} == {RR}
            assert {os.sched_getparam(t).sched_priority for t in _threads(agent.pid)} == {PrioritySettings().realtime_priority}
            assert {_policy(t) for t in _threads(record.pid)} == {os.SCHED_OTHER}
            assert {os.getpriority(os.PRIO_PROCESS, t) for t in _threads(record.pid)} == {PrioritySettings().observer_nice}
        finally:
            for p in procs:
                p.send_signal(signal.SIGTERM)
            for p in procs:
                p.communicate(timeout=30)
    assert [p.returncode for p in procs] == [0, 0]
