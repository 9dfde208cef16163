"""The numeric check of reward code, run in a process of its own (`RewardSandbox`).

A program that passed the static check (racelab.tasks.reward_check) is loaded and run by a check
process, never by the caller: whatever it does (a computation that takes too long, an allocation of all
memory, a crash of the interpreter) costs the caller a rejection with the reason, not a hang or an abort.
The process runs a program as training does, under its run-time bounds (racelab.tasks.reward_guard: no
intermediate tensor beyond a few elements per environment, no gather, no unbounded integer), which hold on
any state; the probes add what only values show: terms that are not finite, term names that change, the
time per call. The process is started once (it imports torch, the expensive part) and serves candidates
one at a time over a pipe; it is killed and started afresh only after a candidate it could not answer
for. Limits:

- wall clock: `CHECK_TIMEOUT_S` per candidate (after the process has started), enforced by the caller,
  which kills the process; a CPU-time limit (RLIMIT_CPU) in the process backs it up should the caller die;
- memory: `MEMORY_LIMIT_MB` of address space beyond what the process holds once torch is loaded
  (RLIMIT_AS), so an allocation bomb fails there with a MemoryError;
- time per call: at the training env count, a program may take at most `MAX_SLOWDOWN` times the seed
  reward's time per call (both measured in the process, on the CPU with one thread, best of a few calls),
  so a program that costs too much on the probes' path (many heavy operations on the up to 16 values per
  environment an intermediate may hold) is refused before training; in training the task holds every
  call to the same limit on its own states (racelab.tasks.reward_program.call_time_limit_s).

Every term must be finite and the term names the same on every batch of `probe_states`: at the small
batch `SMALL_BATCH` and at the training env count, each of the kinds "mixed" (random states of a track's
scale with degenerate and edge rows: hovering, on the gate centre, saturated actions ±1 and actions
beyond the clamp, a crash step, a gate-pass step, the first step after a reset, very fast flight),
"quiet" (every environment on the first step after a reset, nothing happening) and "eventful" (every
flag set, every action saturated, fast).
"""

from __future__ import annotations

import atexit
import json
import os
import select
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

from racelab.tasks.reward_check import RewardCodeError, check_reward_code
from racelab.tasks.reward_program import MAX_SLOWDOWN, SEED_REWARD, best_call_time

#: Wall-clock seconds one candidate's numeric check may take (after the check process has started).
CHECK_TIMEOUT_S = 60.0
#: Seconds the check process may take to start (importing torch on a loaded machine).
STARTUP_TIMEOUT_S = 300.0
#: Address space the check process may add to what it holds once torch is loaded [MiB].
MEMORY_LIMIT_MB = 2048
#: The small batch of the numeric check.
SMALL_BATCH = 256
#: The env count the check runs at besides the small batch when the caller names none (the default
#: env.num_envs).
DEFAULT_TRAIN_ENVS = 4096
#: Timed calls per program (after one untimed warm-up); the best counts.
TIMING_REPEATS = 5
#: The kinds of probe batches (see the module docstring).
PROBE_KINDS = ("mixed", "quiet", "eventful")

class SandboxError(RuntimeError):
    """The check process could not be started (no candidate's fault); the message says why."""


# ---------------------------------------------------------------------------------------------- probe states
def probe_states(num_envs: int = SMALL_BATCH, *, seed: int = 0, kind: str = "mixed"):
    """A batch of synthetic step states for the numeric check (see the module docstring for the kinds).

    "mixed": random positions, velocities, attitudes, actions and gates around a track's scale, 20 % of
    each flag set, and (as far as `num_envs` reaches) the rows: 0 hovering (v = 0, ω = 0), 1 on the target
    gate's centre, 2 the next gate on the target, 3 all three, 4 level attitude, 5 actions all −1, 6 all +1,
    7 alternating ±1, 8 all 1.5 and 9 all −4 (beyond the clamp), 10 a crash step, 11 a gate-pass step
    (progress jumps, the new gate far, tight pair and entry), 12 the first step after a reset (at rest,
    level, nothing set), 13 crash and pass at once, 14 very fast flight and body rates, 15 far from
    everything, 16 on the gate's crossing plane, 17 upside down.
    """
    import torch

    from racelab.tasks.transition import StepTransition

    if kind not in PROBE_KINDS:
        raise ValueError(f"unknown probe kind {kind!r}; kinds: {', '.join(PROBE_KINDS)}")
    g = torch.Generator().manual_seed(seed)
    n = num_envs

    def rand(*shape, scale=1.0):
        return (torch.rand(*shape, generator=g) * 2 - 1) * scale

    pos = rand(n, 3, scale=6.0)
    pos[:, 2] = pos[:, 2].abs() * 0.5
    lin_vel, ang_vel = rand(n, 3, scale=10.0), rand(n, 3, scale=8.0)
    quat = torch.randn(n, 4, generator=g)
    quat = quat / quat.norm(dim=1, keepdim=True)
    gate_pos, next_gate_pos = rand(n, 3, scale=6.0), rand(n, 3, scale=6.0)
    normal = torch.randn(n, 3, generator=g)
    normal = normal / normal.norm(dim=1, keepdim=True)
    actions = rand(n, 4)
    flags = torch.rand(n, 4, generator=g) < 0.2
    progress_delta = rand(n, scale=0.3)
    action_delta_sq = (rand(n, 4) ** 2).sum(dim=1) * 4
    gate_local = rand(n, 3, scale=3.0)
    level = torch.tensor([1.0, 0.0, 0.0, 0.0])
    if kind == "mixed":
        state = {"pos": pos, "lin_vel": lin_vel, "ang_vel": ang_vel, "quat": quat, "actions": actions,
                 "flags": flags, "progress_delta": progress_delta, "action_delta_sq": action_delta_sq,
                 "gate_local": gate_local, "next_gate_pos": next_gate_pos}

        def put(i: int, **values) -> None:
            if i < n:
                for name, value in values.items():
                    state[name][i] = value

        put(0, lin_vel=0.0, ang_vel=0.0)  # hovering
        put(1, pos=gate_pos[min(1, n - 1)])  # on the gate centre
        put(2, next_gate_pos=gate_pos[min(2, n - 1)])  # next gate on the target
        put(3, pos=gate_pos[min(3, n - 1)], lin_vel=0.0, next_gate_pos=gate_pos[min(3, n - 1)])  # all at once
        put(4, quat=level)
        put(5, actions=-1.0)  # saturated
        put(6, actions=1.0)
        put(7, actions=torch.tensor([1.0, -1.0, 1.0, -1.0]))
        put(8, actions=1.5)  # beyond the clamp
        put(9, actions=-4.0)
        put(10, flags=torch.tensor([False, False, True, False]), lin_vel=torch.tensor([0.0, 0.0, -8.0]),
            progress_delta=-0.3)  # a crash step
        put(11, flags=torch.tensor([True, True, False, True]), progress_delta=1.0,
            gate_local=torch.tensor([6.0, 0.0, 0.0]))  # a gate-pass step: the new target far ahead
        put(12, lin_vel=0.0, ang_vel=0.0, quat=level, actions=0.0, action_delta_sq=0.0, progress_delta=0.0,
            flags=False)  # the first step after a reset
        put(13, flags=True)  # crash and pass at once
        put(14, lin_vel=torch.tensor([40.0, 0.0, 0.0]), ang_vel=40.0)  # very fast
        put(15, pos=torch.tensor([60.0, -60.0, 3.0]), next_gate_pos=-60.0)  # far from everything
        put(16, gate_local=0.0)  # on the crossing plane
        put(17, quat=torch.tensor([0.0, 1.0, 0.0, 0.0]))  # upside down
    elif kind == "quiet":  # every environment on the first step after a reset: at rest, level, nothing set
        lin_vel.zero_()
        ang_vel.zero_()
        quat[:] = level
        actions.zero_()
        action_delta_sq.zero_()
        progress_delta.zero_()
        flags.zero_()
    else:  # "eventful": every flag, every action saturated, fast
        flags.fill_(True)
        actions = torch.where(actions >= 0, 1.0, -1.0)
        lin_vel = lin_vel * 4.0
        ang_vel = ang_vel * 4.0
        progress_delta.fill_(1.0)
        action_delta_sq.fill_(16.0)
    return StepTransition(
        passed=flags[:, 0], progress_delta=progress_delta, tight_pair=flags[:, 1], speed=lin_vel.norm(dim=1),
        action_delta_sq=action_delta_sq, crash=flags[:, 2], entry=flags[:, 3], pos=pos, lin_vel=lin_vel,
        ang_vel=ang_vel, quat=quat, actions=actions, gate_pos=gate_pos, gate_normal=normal,
        next_gate_pos=next_gate_pos, gate_local=gate_local, dt=0.02,
    )


# ---------------------------------------------------------------------------------------------- the caller's side
class RewardSandbox:
    """The check process and the caller's end of its pipe; `check(source)` is the numeric check.

    Thread-safe (one candidate at a time). The process starts on the first check and is killed by
    `close()`, at interpreter exit, or after a candidate that timed out or killed it.
    """

    def __init__(self, *, timeout_s: float = CHECK_TIMEOUT_S, memory_mb: int = MEMORY_LIMIT_MB,
                 max_slowdown: float = MAX_SLOWDOWN, startup_timeout_s: float = STARTUP_TIMEOUT_S) -> None:
        self.timeout_s = timeout_s
        self.memory_mb = memory_mb
        self.max_slowdown = max_slowdown
        self.startup_timeout_s = startup_timeout_s
        self.last: dict[str, Any] = {}  # the last accepted candidate's measurements
        self.starts = 0  # check processes started so far
        self._proc: subprocess.Popen | None = None
        self._stderr = None
        self._buf = b""
        self._lock = threading.Lock()

    # -------------------------------------------------------------------------- the process
    def _start(self) -> None:
        root = str(Path(__file__).resolve().parents[2])  # the directory holding the racelab package
        env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1",
                   PYTHONPATH=os.pathsep.join(p for p in (root, os.environ.get("PYTHONPATH")) if p))
        self._stderr = tempfile.TemporaryFile()
        self._buf = b""
        # A session of its own: a Ctrl-C at the terminal reaches the caller, which kills the process.
        self._proc = subprocess.Popen(
            [sys.executable, "-m", "racelab.search.reward_sandbox", str(self.memory_mb)],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=self._stderr, env=env, start_new_session=True)
        self.starts += 1
        try:
            status, msg = self._read(time.monotonic() + self.startup_timeout_s)
        except BaseException:
            self._kill()
            raise
        if status != "ok" or not msg.get("ready"):
            tail = self._stderr_tail()
            self._kill()
            why = "timed out" if status == "timeout" else "exited"
            raise SandboxError(f"the reward-code check process {why} before it was ready"
                               + (f"; its stderr:\n{tail}" if tail else ""))

    def _kill(self) -> None:
        proc, self._proc = self._proc, None
        if proc is not None:
            if proc.poll() is None:
                proc.kill()
            proc.wait()
            for f in (proc.stdin, proc.stdout):
                if f is not None:
                    f.close()
        if self._stderr is not None:
            self._stderr.close()
            self._stderr = None

    def _stderr_tail(self, n: int = 1500) -> str:
        if self._stderr is None:
            return ""
        size = self._stderr.seek(0, os.SEEK_END)
        self._stderr.seek(max(0, size - 4 * n))
        return self._stderr.read().decode(errors="replace").strip()[-n:]

    def _read(self, deadline: float) -> tuple[str, dict]:
        """One JSON line from the process: ("ok", message), ("timeout", {}) or ("eof", {})."""
        fd = self._proc.stdout.fileno()
        while b"\n" not in self._buf:
            left = deadline - time.monotonic()
            if left <= 0:
                return "timeout", {}
            ready, _, _ = select.select([fd], [], [], left)
            if not ready:
                return "timeout", {}
            data = os.read(fd, 1 << 16)
            if not data:
                return "eof", {}
            self._buf += data
        line, self._buf = self._buf.split(b"\n", 1)
        return "ok", json.loads(line)

    def close(self) -> None:
        """Kill the check process (a later check starts a new one)."""
        with self._lock:
            self._kill()

    def __enter__(self) -> RewardSandbox:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -------------------------------------------------------------------------- the check
    def check(self, source: str, *, train_envs: int = DEFAULT_TRAIN_ENVS) -> list[str]:
        """The static check here, then the numeric check in the check process; returns the term names or
        raises `RewardCodeError` with the reason (a timeout and a dead check process included). Raises
        `SandboxError` only when the check process cannot be started at all.
        """
        check_reward_code(source)  # bounded: it cannot hang or crash this process
        request = {"source": source, "train_envs": int(train_envs), "max_slowdown": self.max_slowdown,
                   "cpu_s": self.timeout_s}
        with self._lock:
            if self._proc is None or self._proc.poll() is not None:
                self._kill()
                self._start()
            try:
                self._proc.stdin.write((json.dumps(request) + "\n").encode())
                self._proc.stdin.flush()
                status, reply = self._read(time.monotonic() + self.timeout_s)
            except BrokenPipeError:
                status, reply = "eof", {}
            except BaseException:  # KeyboardInterrupt included: never leave a computing process behind
                self._kill()
                raise
            if status == "timeout":
                self._kill()
                raise RewardCodeError(f"numeric check timed out after {self.timeout_s:g} s (the program does not "
                                      "finish: a computation that grows without bound?)")
            if status == "eof":
                code = self._proc.wait()
                tail = self._stderr_tail(300)
                self._kill()
                how = f"signal {-code}" if code < 0 else f"exit code {code}"
                raise RewardCodeError(f"numeric check: the check process died ({how}) running the program"
                                      + (f"; its stderr ends: {tail}" if tail else ""))
        if not reply.get("ok"):
            raise RewardCodeError(reply.get("error") or "numeric check failed")
        self.last = reply
        return list(reply["terms"])


_DEFAULT: RewardSandbox | None = None
_DEFAULT_LOCK = threading.Lock()


def default_sandbox() -> RewardSandbox:
    """The process-wide sandbox with the default limits (its check process is shared by all callers)."""
    global _DEFAULT
    with _DEFAULT_LOCK:
        if _DEFAULT is None:
            _DEFAULT = RewardSandbox()
            atexit.register(_DEFAULT.close)
        return _DEFAULT


# ---------------------------------------------------------------------------------------------- the process's side
def _limit_memory(memory_mb: int) -> None:
    """RLIMIT_AS: what the process maps now (torch loaded) plus `memory_mb`."""
    import resource

    try:
        with open("/proc/self/statm") as f:
            now = int(f.read().split()[0]) * os.sysconf("SC_PAGE_SIZE")
    except OSError:  # not Linux: no address-space accounting to start from (RLIMIT_AS is Linux's anyway)
        return
    limit = now + memory_mb * 2**20
    _, hard = resource.getrlimit(resource.RLIMIT_AS)
    if hard != resource.RLIM_INFINITY:
        limit = min(limit, hard)
    resource.setrlimit(resource.RLIMIT_AS, (limit, hard))


def _limit_cpu(seconds: float) -> None:
    """RLIMIT_CPU a little beyond this candidate's wall-clock limit (SIGXCPU ends the process)."""
    import resource

    used = resource.getrusage(resource.RUSAGE_SELF)
    limit = int(used.ru_utime + used.ru_stime + seconds + 10)
    _, hard = resource.getrlimit(resource.RLIMIT_CPU)
    if hard != resource.RLIM_INFINITY:
        limit = min(limit, hard)
    resource.setrlimit(resource.RLIMIT_CPU, (limit, hard))


def check_numerics(fn, seed_fn, *, train_envs: int, max_slowdown: float = MAX_SLOWDOWN) -> dict[str, Any]:
    """The numeric check of a loaded program (in the check process): finite, the same term names on every
    probe batch, and within `max_slowdown` × the seed's time per call at `train_envs`. Returns the term
    names and the times or raises `RewardCodeError`.
    """
    from racelab.tasks.reward_program import check_finite

    names: list[str] | None = None

    def finite(n: int, kind: str) -> None:
        nonlocal names
        try:
            terms = check_finite(fn, probe_states(n, kind=kind))
        except RewardCodeError as exc:
            raise RewardCodeError(f"numeric check ({kind} states, {n} envs): {exc}") from None
        if names is None:
            names = list(terms)
        elif set(terms) != set(names):
            raise RewardCodeError(f"numeric check ({kind} states, {n} envs): the term names changed from "
                                  f"{sorted(names)} to {sorted(terms)} (they must be the same every step)")

    for kind in PROBE_KINDS:
        finite(SMALL_BATCH, kind)
    # The time per call at the training env count before its other batches: a program whose cost explodes
    # there is refused after one call.
    s = probe_states(train_envs)
    best_call_time(seed_fn, s, 1)  # warm-up
    seed_t = best_call_time(seed_fn, s, TIMING_REPEATS)
    try:
        first = best_call_time(fn, s, 1)  # also the warm-up; a very slow program is refused on it alone
        t = first if first > 10 * max_slowdown * seed_t else min(first, best_call_time(fn, s, TIMING_REPEATS))
    except RewardCodeError as exc:
        raise RewardCodeError(f"numeric check (mixed states, {train_envs} envs): {exc}") from None
    if t > max_slowdown * seed_t:
        raise RewardCodeError(f"numeric check: too slow, {t * 1e3:.3g} ms per call at {train_envs} envs, "
                              f"{t / seed_t:.0f}× the seed reward's {seed_t * 1e3:.3g} ms (at most "
                              f"{max_slowdown:g}×; does its cost grow faster than the number of environments?)")
    if train_envs != SMALL_BATCH:
        for kind in PROBE_KINDS:
            finite(train_envs, kind)
    return {"terms": names, "seconds": t, "seed_seconds": seed_t, "slowdown": t / seed_t}


def _serve(memory_mb: int) -> None:
    """The check process: one JSON request per line on stdin, one JSON reply per line."""
    out = os.fdopen(os.dup(1), "w", buffering=1)
    os.dup2(2, 1)  # anything printed goes to stderr, not into the replies
    import torch

    from racelab.tasks.reward_program import load_reward_program

    torch.set_num_threads(1)
    seed_fn = load_reward_program(SEED_REWARD)
    check_numerics(seed_fn, seed_fn, train_envs=SMALL_BATCH)  # warm up the ops the seed uses
    _limit_memory(memory_mb)
    out.write(json.dumps({"ready": True}) + "\n")
    for line in sys.stdin:
        request = json.loads(line)
        _limit_cpu(float(request["cpu_s"]))
        try:
            fn = load_reward_program(request["source"])
            reply = {"ok": True, **check_numerics(fn, seed_fn, train_envs=int(request["train_envs"]),
                                                  max_slowdown=float(request["max_slowdown"]))}
        except RewardCodeError as exc:
            reply = {"ok": False, "error": str(exc)}
        except MemoryError:
            reply = {"ok": False, "error": f"numeric check: out of memory (limit {memory_mb} MiB)"}
        except Exception as exc:  # noqa: BLE001 - whatever the program did, the reply names it
            reply = {"ok": False, "error": f"numeric check: {type(exc).__name__}: {str(exc)[:500]}"}
        out.write(json.dumps(reply) + "\n")


if __name__ == "__main__":
    _serve(int(sys.argv[1]))
