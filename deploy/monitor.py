"""The supervisor's view of a run: it evaluates and audits what the world and the robots publish.

:class:`Monitor` is the evaluation, without I/O: fed the decoded ground
truth, estimates and statuses (in any order), it evaluates every step once
all robots alive through it have reported (OSPA of the union of the robots'
estimates against the ground truth, explored fraction, robots per strategy,
the team's PHD mass), audits the neighbour traffic (a neighbour message must
go to one of its sender's links of that step, from the robots' statuses)
and summarises the run. Where the evaluated steps go is up to its sinks:
:class:`CsvSink` (``metrics.csv``, ``targets.csv``), the supervisor's
Rerun sink (the recording), and :func:`progress_line` for the terminal.

What it keeps is bounded whatever comes: only reports of the robots of the
run (``0 .. robots - 1``) and, of the steps not evaluated yet, only those
within :data:`AHEAD_STEPS` of the next one to evaluate. The rest is counted
as bad (``bad_messages_seen``) and dropped, with one log line per kind of
problem every few seconds at most.
"""

from __future__ import annotations

import csv
import logging
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from deploy import scenario as scen
from protocol import codec, keys
from protocol.errors import ProtocolError
from protocol.io.ratelog import RateLimitedLog
from protocol.messages import Checkpoint, GroundTruth, Resend, RobotStatus, TargetEstimates, Unlink, WaitReport
from world.metrics import ospa

log = logging.getLogger("scout.run")

#: How far ahead of the next step to evaluate a report may be to be kept [steps]. The world is never
#: more than one step past the reports the supervisor's session has received (it ends a step only once
#: every robot commanded it, and a robot publishes its estimates and status before its command); what
#: runs further ahead is one subscription's thread falling behind another's in a busy supervisor (the
#: truths get ahead of the statuses), by far fewer steps than this. A report further ahead is dropped:
#: that bounds what is kept to this many steps of the run's robots.
AHEAD_STEPS = 1000

#: Most neighbour messages of one robot's step (and try) kept for the audit until its status comes. A
#: step sends each link a handful of messages, and a stalled one a Resend every few seconds.
PENDING_PER_SENDER_STEP = 10_000


@dataclass
class StepRecord:
    step: int
    time_s: float
    ospa_m: float
    explored: float
    true_count: int
    est_count: int
    strategies: dict[int, int]  # strategy code -> robots that chose it
    phd_mass: float  # the team's PHD mass (from the robots' statuses)


@dataclass
class Monitor:
    """Evaluates the run from what the world and the robots publish (no robot talks to it)."""

    sc: scen.Scenario
    sinks: list = field(default_factory=list)  # each gets every evaluated step: write(record, truth, estimates, mass)
    truths: dict[int, GroundTruth] = field(default_factory=dict)
    estimates: dict[int, dict[int, np.ndarray]] = field(default_factory=dict)
    statuses: dict[int, dict[int, RobotStatus]] = field(default_factory=dict)
    # The audit, by (sender, step, attempt): messages not checked yet ([(to, kind)]), and its links then.
    pending_nbr: dict[tuple[int, int, int], list[tuple[int, str]]] = field(default_factory=dict)
    links_at: dict[tuple[int, int, int], set[int]] = field(default_factory=dict)
    checkpoint_links: dict[tuple[int, int, int], set[int]] = field(default_factory=dict)  # its next links
    pending_checkpoints: dict[tuple[int, int, int], list[tuple[int, str]]] = field(default_factory=dict)
    records: list[StepRecord] = field(default_factory=list)
    violations: list[str] = field(default_factory=list)
    messages: dict[int, int] = field(default_factory=dict)
    nbytes: dict[int, int] = field(default_factory=dict)
    reported: dict[int, tuple[int, int]] = field(default_factory=dict)  # robot -> its (messages, bytes) sent
    audited_messages: int = 0  # neighbour messages checked against their sender's links
    audited_steps: set[int] = field(default_factory=set)
    bad: int = 0
    done_step: int = -1
    waits: dict = field(default_factory=dict)  # (role, id) -> its latest WaitReport
    robots_lost: list = field(default_factory=list)  # (robot, step, PHD mass it last reported held)
    last_mass: dict = field(default_factory=dict)  # robot -> the PHD mass of its latest status
    recovered: dict = field(default_factory=dict)  # robot -> the mass it adopted over the run, latest
    tries: dict = field(default_factory=dict)  # step -> its last try (attempt), for steps tried again
    _alive_before: set | None = None
    _parsed: dict = field(default_factory=dict)  # neighbour keys seen (a few per link), parsed once
    _log: RateLimitedLog = field(default_factory=lambda: RateLimitedLog(log))  # what it drops, rate-limited

    # --- inputs --------------------------------------------------------------
    def dispatch(self, key: str, data: bytes) -> None:
        family = key.split("/", 3)[2] if key.count("/") >= 2 else ""
        if family == "nbr":
            self.on_nbr(key, data)
        elif family == "status":
            self.on_status(key, data)
        elif family == "est":
            self.on_estimates(key, data)
        elif key.endswith("/world/truth"):
            self.on_truth(key, data)
        elif family == "wait":
            self.on_wait(key, data)

    def _decode(self, key: str, data: bytes, kind: type):
        """The message of ``kind`` in ``data``, or None (counted and logged) if it is bad, or if it is not one
        to keep: a robot's that is no robot of the run, or of a step too far ahead (:data:`AHEAD_STEPS`)."""
        try:
            msg = codec.decode(data, kind)
        except ProtocolError as e:
            self._bad(key, e)
            return None
        robots = self.sc.mission.robots
        if kind is WaitReport:  # the world's, or a robot's of the run
            who_ok = (msg.role, msg.id) == ("world", 0) or (msg.role == "robot" and msg.id < robots)
        else:  # a robot's report (the ground truth has no sender: the world's)
            who_ok = getattr(msg, "sender", 0) < robots
        if not who_ok:
            self._bad(key, ProtocolError("not from the world or a robot of the run"), "not a robot of the run")
            return None
        if msg.step > self.done_step + 1 + AHEAD_STEPS:
            self._bad(key, ProtocolError(f"step {msg.step} is too far ahead of the evaluation (at step "
                                         f"{self.done_step + 1})"), "too far ahead")
            return None
        return msg

    def on_wait(self, key: str, data: bytes) -> None:
        w = self._decode(key, data, WaitReport)
        if w is None:
            return
        self.waits[(w.role, w.id)] = w

    def describe_waits(self) -> str:
        """The latest wait reports of the step after the last completed one, world first."""
        now = [w for w in self.waits.values() if w.step > self.done_step]
        if not now:
            return "no process reported what it waits for"
        now.sort(key=lambda w: (w.role != "world", w.id))
        return "; ".join(f"{w.role} {w.id} at step {w.step} waits for {w.waiting_for}" for w in now)

    def on_truth(self, key: str, data: bytes) -> None:
        t = self._decode(key, data, GroundTruth)
        if t is None:
            return
        old = self.truths.get(t.step)
        if old is None or t.attempt >= old.attempt:  # a step's later try replaces the earlier
            self.truths[t.step] = t
            if t.attempt > 0:
                self.tries[t.step] = t.attempt
        self._try_finalise()

    def on_estimates(self, key: str, data: bytes) -> None:
        e = self._decode(key, data, TargetEstimates)
        if e is None:
            return
        got = self.estimates.setdefault(e.step, {})
        if e.sender not in got or e.attempt >= got[e.sender][0]:
            got[e.sender] = (e.attempt, np.asarray(e.positions_m).reshape(-1, 2))
        self._try_finalise()

    def on_status(self, key: str, data: bytes) -> None:
        s = self._decode(key, data, RobotStatus)
        if s is None:
            return
        got = self.statuses.setdefault(s.step, {})
        if s.sender in got and s.attempt < got[s.sender].attempt:
            return
        got[s.sender] = s
        self.reported[s.sender] = (s.messages_sent, s.bytes_sent)
        if s.step >= self.last_mass.get(s.sender, (-1, 0.0))[0]:
            self.last_mass[s.sender] = (s.step, s.phd_mass)
            self.recovered[s.sender] = s.phd_mass_adopted
        sk = (s.sender, s.step, s.attempt)
        links = self.links_at[sk] = set(s.links.tolist())
        # Its checkpoint for the next step went to its next links (after the last step, no status says so).
        self.checkpoint_links[sk] = nxt = set(s.next_links.tolist())
        self._audit(s.sender, s.step, links, self.pending_nbr.pop(sk, []), nxt)
        self._audit(s.sender, s.step + 1, nxt, self.pending_checkpoints.pop(sk, []))
        self._try_finalise()

    def on_nbr(self, key: str, data: bytes) -> None:
        """A neighbour message: checked against its sender's links of the step it carries.

        The step comes from the payload, not from the order of arrival, so a
        status that overtakes its sender's last messages (separate
        subscriptions arrive on separate threads) cannot misattribute them.
        """
        k = self._parsed.get(key)
        if k is None:
            try:
                k = keys.parse_key(key)
            except ProtocolError as e:
                self._bad(key, e)
                return
            if len(self._parsed) >= 4096:
                self._parsed.clear()
            self._parsed[key] = k
        robots = self.sc.mission.robots
        if not k.frm < robots:
            self._bad(key, ProtocolError(f"robot {k.frm} is not a robot of the run"), "not a robot of the run")
            return
        self.messages[k.frm] = self.messages.get(k.frm, 0) + 1
        self.nbytes[k.frm] = self.nbytes.get(k.frm, 0) + len(data)
        try:
            raw = codec.unseal(data)
        except ProtocolError as e:
            self._bad(key, e)
            return
        step, attempt = codec.peek_step_attempt(raw)
        # Far ahead, it would never be cleaned up; a step is tried again once per robot that dies in it.
        if step is None or step > self.done_step + 1 + AHEAD_STEPS or attempt > robots:
            self._bad(key, ProtocolError(f"no plausible step and try in the message ({step}, {attempt})"),
                      "no plausible step")
            return
        if k.kind == Checkpoint.KIND:  # sent in the step before its own: to its sender's next links then
            sk = (k.frm, step - 1, attempt)
            links, pending = self.checkpoint_links.get(sk), self.pending_checkpoints
        else:
            sk = (k.frm, step, attempt)
            links, pending = self.links_at.get(sk), self.pending_nbr
        if self.sc.mission.neighbour_audit != "full" and not audit_window(sk[1]):
            return  # the sampled audit checks its windows' steps only (a subscription outlives its window a little)
        if links is None:
            waiting = pending.setdefault(sk, [])
            if len(waiting) >= PENDING_PER_SENDER_STEP:
                self._bad(key, ProtocolError(f"robot {k.frm} sent more than {PENDING_PER_SENDER_STEP} messages "
                                             f"in step {sk[1]} before its status"), "too many messages")
                return
            waiting.append((k.to, k.kind))
        else:
            self._audit(k.frm, step, links, [(k.to, k.kind)], self.checkpoint_links.get(sk, set()))

    def _audit(self, sender: int, step: int, links: set[int], sent: list[tuple[int, str]],
               next_links: set[int] = frozenset()) -> None:
        if not sent:
            return
        self.audited_messages += len(sent)
        self.audited_steps.add(step)
        for to, kind in sent:
            if kind == Resend.KIND and to in next_links:  # it waits for their Checkpoint of the next step
                continue
            if to not in links and kind != Unlink.KIND:  # an Unlink answers a robot that is not a link
                self.violations.append(f"step {step}: robot {sender} sent {kind} to {to}, "
                                       f"not one of its links {sorted(links)}")

    def _bad(self, key: str, e: Exception, why: str = "bad message") -> None:
        """Count and log (rate-limited, per ``why``: a fixed text) a message that is dropped."""
        self.bad += 1
        self._log(why, "monitor: dropped a message on %s: %s", key, e)

    # --- evaluation ------------------------------------------------------------
    @property
    def complete(self) -> bool:
        """Every step is evaluated and the world's final ground truth has come: nothing more is to come."""
        steps = self.sc.steps
        return self.done_step >= steps - 1 and steps in self.truths

    def _try_finalise(self) -> None:
        while True:
            k = self.done_step + 1
            t = self.truths.get(k)
            if t is None:
                return
            # Step k is over once the next step's truth has come (until then the world may try step k
            # again: a robot died before it commanded). Each robot of step k's last try publishes its
            # estimates, then its status: wait for both (strategy counts) of that try, however late they
            # come (estimates, statuses and truths arrive on separate zenoh threads, so a later truth
            # can overtake them). A robot that died in step k after it commanded is in that try too.
            if k + 1 not in self.truths:
                return
            awaited = set(t.robot_ids.tolist())
            got = {i: p for i, (a, p) in self.estimates.get(k, {}).items() if a == t.attempt}
            statuses = {i for i, s in self.statuses.get(k, {}).items() if s.attempt == t.attempt}
            if not (awaited <= set(got) and awaited <= statuses):
                return
            self._finalise(k, t, {i: got[i] for i in sorted(awaited)}, awaited)

    def _finalise(self, k: int, t: GroundTruth, got: dict[int, np.ndarray], awaited: set[int]) -> None:
        """Evaluate step ``k`` from the reports of the robots ``awaited`` (alive through the step), so that
        a robot dying in the step counts the same however fast its last reports travelled."""
        m = self.sc.mission
        est = np.concatenate([got[i] for i in sorted(got)]) if got else np.zeros((0, 2))
        d = ospa(t.target_positions_m, est, m.ospa_c_m, m.ospa_p)
        strategies: dict[int, int] = {}
        step_statuses = {i: s for i, s in self.statuses.get(k, {}).items() if i in awaited}
        for i in sorted(step_statuses):
            strategies[step_statuses[i].strategy] = strategies.get(step_statuses[i].strategy, 0) + 1
        mass = sum(step_statuses[i].phd_mass for i in sorted(step_statuses))
        r = StepRecord(k, t.time_s, d, t.explored_fraction, len(t.target_ids), len(est), strategies, mass)
        self.records.append(r)
        alive = set(t.robot_ids.tolist())
        before = set(range(m.robots)) if self._alive_before is None else self._alive_before  # (step 0: the fleet)
        self.robots_lost += [(i, k, self.last_mass.get(i, (-1, 0.0))[1]) for i in sorted(before - alive)]
        self._alive_before = alive
        for sink in self.sinks:
            sink.write(r, t, got)
        self.done_step = k
        for store in (self.truths, self.estimates, self.statuses):
            for old in [s for s in store if s < k - 2]:
                del store[old]
        # Messages of a step whose status never came (a robot that died) stay unchecked.
        for store in (self.links_at, self.pending_nbr, self.checkpoint_links, self.pending_checkpoints):
            for old in [sk for sk in store if sk[1] < k - 5]:
                del store[old]

    def summary(self) -> dict:
        m = self.sc.mission
        recs = self.records
        out: dict = {}
        if recs:
            times = np.array([r.time_s for r in recs])
            o = np.array([r.ospa_m for r in recs])
            ex = np.array([r.explored for r in recs])
            last = times >= times[-1] - 1000.0 + 1e-9
            reach = np.flatnonzero(ex >= 0.99)
            out = {
                "final_ospa_m": float(o[-1]),
                "mean_ospa_last_1000s_m": float(o[last].mean()),
                "final_explored_fraction": float(ex[-1]),
                "time_to_99pct_explored_s": float(times[reach[0]]) if reach.size else None,
                "explored_fraction_at_s": {str(s): float(ex[np.searchsorted(times, s, side="right") - 1])
                                           for s in (500, 1000, 2000, 4000)
                                           if times[-1] + self.sc.world.dt_s >= s},
                "steps_evaluated": len(recs),
            }
        out["ospa"] = {"c_m": m.ospa_c_m, "p": m.ospa_p}
        robots = sorted(set(self.reported) | set(range(m.robots)))
        # The robots' own counters (every neighbour message they sent), from their last status.
        out["messages_per_robot"] = {str(i): self.reported.get(i, (0, 0))[0] for i in robots}
        out["bytes_per_robot"] = {str(i): self.reported.get(i, (0, 0))[1] for i in robots}
        audit = {"mode": m.neighbour_audit, "messages_checked": self.audited_messages,
                 "steps_checked": len(self.audited_steps)}
        if m.neighbour_audit == "full":  # every message was seen: the robots' counters must agree
            audit["messages_seen_per_robot"] = {str(i): self.messages.get(i, 0) for i in robots}
            audit["bytes_seen_per_robot"] = {str(i): self.nbytes.get(i, 0) for i in robots}
        out["neighbour_audit"] = audit
        out["neighbour_violations"] = len(self.violations)
        out["neighbour_violation_examples"] = self.violations[:10]
        out["bad_messages_seen"] = self.bad
        return out


#: The sampled neighbour audit watches AUDIT_WINDOW_STEPS steps in every AUDIT_PERIOD_STEPS, from step 0.
AUDIT_PERIOD_STEPS = 100
AUDIT_WINDOW_STEPS = 10


def audit_window(step: int) -> bool:
    """Is ``step`` in a window of the sampled audit?"""
    return step % AUDIT_PERIOD_STEPS < AUDIT_WINDOW_STEPS


class CsvSink:
    """Writes ``metrics.csv`` (one row per step) and ``targets.csv`` (truth and estimates) as steps come."""

    METRICS = ["time_s", "step", "ospa_m", "explored_fraction", "true_targets", "estimated_targets",
               "robots_explore", "robots_cover", "robots_track", "phd_mass"]
    TARGETS = ["time_s", "kind", "id", "x_m", "y_m"]

    def __init__(self, out: Path) -> None:
        self._metrics_f = open(out / "metrics.csv", "w", newline="")
        self._targets_f = open(out / "targets.csv", "w", newline="")
        self.metrics = csv.writer(self._metrics_f)
        self.targets = csv.writer(self._targets_f)
        self.metrics.writerow(self.METRICS)
        self.targets.writerow(self.TARGETS)

    def write(self, r: StepRecord, t: GroundTruth, got: dict[int, np.ndarray]) -> None:
        s = r.strategies
        self.metrics.writerow([f"{r.time_s:.3f}", r.step, f"{r.ospa_m:.6f}", f"{r.explored:.6f}", r.true_count,
                               r.est_count, s.get(1, 0), s.get(2, 0), s.get(3, 0), f"{r.phd_mass:.9f}"])
        self._metrics_f.flush()  # a row per step, readable as it comes (progress, scout bench scale)
        for tid, p in zip(t.target_ids.tolist(), t.target_positions_m):
            self.targets.writerow([f"{r.time_s:.3f}", "truth", tid, f"{p[0]:.4f}", f"{p[1]:.4f}"])
        n = 0
        for i in sorted(got):
            for p in got[i]:
                self.targets.writerow([f"{r.time_s:.3f}", "estimate", f"{i}.{n}", f"{p[0]:.4f}", f"{p[1]:.4f}"])
                n += 1

    def close(self) -> None:
        self._metrics_f.close()
        self._targets_f.close()


def progress_line(r: StepRecord, steps: int, dt_s: float, wall_s: float, idle_s: float) -> str:
    """The one-line progress report of a run after evaluated step ``r``."""
    line = (f"[{_bar(r.step / max(steps, 1))}] t={r.time_s:6.0f}/{steps * dt_s:.0f} s  "
            f"x{r.time_s / max(wall_s, 1e-9):5.1f} real time  explored {r.explored:6.1%}  "
            f"OSPA {r.ospa_m:5.2f} m  S1/S2/S3 {r.strategies.get(1, 0)}/{r.strategies.get(2, 0)}/"
            f"{r.strategies.get(3, 0)}")
    if idle_s > 10.0:
        line += f"  (no step for {idle_s:.0f} s)"
    return line


def _bar(frac: float, width: int = 24) -> str:
    n = int(round(max(0.0, min(1.0, frac)) * width))
    return "#" * n + "." * (width - n)
