"""Seeded fuzzing of the two pure cores: PlannerCore (states in) and SimRunner (commands in).

Every input is drawn from one ``numpy.random.Generator`` with a fixed seed (the environment
variable ``TMAML_FUZZ_SEED`` picks another one), so a failure names its case index and
reruns identically. Each answer is checked against a model of the README table "Defined
behaviour on bad input" written here independently of the code under test:

* planner: random and malformed states (NaN, inf, huge and negative values in every float
  field, bad routes, duplicate ids, unknown layouts, 0 to 1,000 vehicles, steps backwards
  and jumping, episode ids changing, stamps far in the past, the future and negative,
  truncated, flipped and garbage bytes) interleaved with the genuine states of a closed
  loop, each through planner_node's own path (``deserialize_message``, then
  ``PlannerCore.on_malformed`` or ``PlannerCore.on_message``), with the rule-based policy
  and a shipped checkpoint. No exception, every command finite and in the action range,
  every bad state a fallback with the documented reason, and a reference core fed only the
  usable states answers those exactly as the fuzzed one: bad input moves nothing;
* runner: random commands (NaN, inf, huge and out-of-range accelerations, wrong steps and
  episodes, duplicates, garbage sources, stamps and policy names, bursts, commands before
  any state and after the last episode) with realtime ticks, lockstep resend checks and
  resets. No exception, the simulator never steps twice on one step, every acceleration
  applied is finite and in range and the one the table says, the episode counters add up
  (each command of a running episode counted once: deciding its step, refused, or ignored
  as a duplicate, late or mismatched; steps = policy commands + fallback steps), and the
  run is the same twice.
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pytest
from builtin_interfaces.msg import Time
from rclpy.serialization import deserialize_message, serialize_message

from intersection_sim.conversions import MAX_OTHERS, PLAUSIBLE, snapshot_from_msg, snapshot_to_msg
from intersection_sim.engine import SimConfig
from intersection_sim.env import IntersectionEnv
from intersection_sim.reward import ACTION_MAX, ACTION_MIN
from intersection_sim.runner import Decision, Ignored, Kind, Mode, SimRunner
from intersection_sim.scenario import ScenarioConfig
from intersection_sim.state import (
    COMFORTABLE_STOP,
    SOURCE_FALLBACK,
    SOURCE_POLICY,
    Command,
    Outcome,
    TrafficSnapshot,
)
from tmaml_msgs.msg import AccelCommand, TrafficState, VehicleState
from tmaml_planner.planner_core import PlannerCore
from tmaml_planner.policies import Policy, load_policy

pytestmark = pytest.mark.ros      # tmaml_msgs and rclpy.serialization (no ROS context)

SEED = int(os.environ.get('TMAML_FUZZ_SEED', '20260808'))
N_STATES = 10_000                 # per policy
N_COMMANDS = 10_000               # per mode
LAYOUTS = ('A', 'B', 'C')         # the README's named layouts
U32 = 2**32 - 1
MAX_AGE, MAX_LEAD = 0.5, 0.5      # s, the planner's defaults
TOL = 1e-6                        # m/s^2, the simulator's tolerance at the action bounds
FLOATS = ('x', 'y', 'yaw', 'speed', 'acceleration', 'length', 'width', 'path_s')
BIG = 1.7976931348623157e308
BAD_FLOATS = (math.nan, math.inf, -math.inf, 1e154, -1e154, 1e308, -1e308, BIG, -BIG,
              -1.0, -0.1, -1e-300, 0.0, -0.0, 5e-324, -5e-324, 1e4, -1e4, 100.0, 50.0, 10.0)


def _fail(where: str, i: int, what: str, exc: BaseException) -> AssertionError:
    return AssertionError(f'{where} (TMAML_FUZZ_SEED={SEED}) case {i} [{what[:300]}]: '
                          f'{type(exc).__name__}: {exc}')


def test_plausible_bounds_are_the_readme_ones():
    """The model below takes its bounds from conversions.PLAUSIBLE: the README's numbers."""
    assert {k: b for k, (_, b) in PLAUSIBLE.items()} == {
        'x': 1e4, 'y': 1e4, 'path_s': 1e4, 'speed': 100.0, 'acceleration': 100.0,
        'length': 50.0, 'width': 10.0, 'yaw': 100.0}
    assert (ACTION_MIN, ACTION_MAX, COMFORTABLE_STOP) == (-6.0, 3.0, -1.0)


# == planner ===============================================================================
def defects(msg: Any) -> list[str]:
    """Every reason the README gives a state an ``invalid`` fallback, as reason tokens."""
    found = []
    if msg.layout not in LAYOUTS:
        found.append('layout ')
    if not math.isfinite(msg.sim_time):
        found.append('sim_time ')
    if len(msg.others) > MAX_OTHERS:
        found.append(f'{len(msg.others)} vehicles ')
    seen: set[int] = set()
    for who, v in [('ego', msg.ego)] + [(f'others[{i}]', o) for i, o in enumerate(msg.others)]:
        for name in FLOATS:
            x = getattr(v, name)
            if not math.isfinite(x) or abs(x) > PLAUSIBLE[name][1]:
                found.append(f'{who}.{name} ')
        found += [f'{who}.{n} ' for n in ('length', 'width') if getattr(v, n) <= 0.0]
        if v.speed < 0.0:
            found.append(f'{who}.speed ')
        if v.route > 2:
            found.append(f'{who}.route ')
        if v.id in seen:
            found.append(f'{who}.id ')
        seen.add(v.id)
    return found


def stamp_ns(msg: Any) -> int:
    return int(msg.header.stamp.sec) * 10**9 + int(msg.header.stamp.nanosec)


def set_stamp(msg: Any, ns: int) -> None:
    sec, nsec = divmod(int(ns), 10**9)
    msg.header.stamp = Time(sec=max(-2**31, min(2**31 - 1, sec)), nanosec=nsec)


def random_vehicle(rng: np.random.Generator, vid: int) -> Any:
    """Return a vehicle with plausible values (anywhere, any heading)."""
    u = rng.random(12)
    return VehicleState(
        id=vid, x=600 * u[0] - 300, y=600 * u[1] - 300, yaw=14 * u[2] - 7, speed=30 * u[3],
        acceleration=12 * u[4] - 8, length=0.5 + 19.5 * u[5], width=0.5 + 3.5 * u[6],
        route=int(3 * u[7]), lane=int(256 * u[8] if u[9] < 0.1 else 3 * u[8]),
        path_s=500 * u[10] - 200, yielding=bool(u[11] < 0.3))


@dataclass
class Genuine:
    """The ongoing episode: a simulator stepped with the planner's answer to each state."""

    rng: np.random.Generator
    env: IntersectionEnv = field(init=False)
    history: list[TrafficSnapshot] = field(default_factory=list)
    sent: bool = False

    def __post_init__(self) -> None:
        self.env = IntersectionEnv(SimConfig(scenario=ScenarioConfig(layouts=LAYOUTS)))
        self._reset(int(self.rng.integers(0, 5)))

    def _reset(self, episode_id: int) -> None:
        snap, _ = self.env.reset(seed=int(self.rng.integers(2**31)),
                                 options={'episode_id': episode_id})
        self.history = [snap]
        self.sent = False

    @property
    def current(self) -> TrafficSnapshot:
        return self.history[-1]

    def advance(self, accel: float) -> TrafficSnapshot:
        """Step with ``accel`` (after the terminal state: the next episode)."""
        if self.env.done:
            ep = self.current.episode_id
            # Mostly the next id; sometimes a restarted simulator (the same id, step 0).
            self._reset(ep if self.rng.random() < 0.15 else ep + 1)
        else:
            self.history.append(self.env.step(accel)[0])
        self.sent = False
        return self.current


@dataclass
class Case:
    """One input: serialized bytes, or a message, and the planner's clock time."""

    what: str
    now_ns: int
    msg: Any = None
    raw: bytes | None = None
    genuine: bool = False


class StateFuzzer:
    """Draws the planner's inputs: genuine states of the closed loop, and bad ones."""

    def __init__(self, rng: np.random.Generator) -> None:
        self.rng = rng
        self.loop = Genuine(rng)
        self.now_ns = 1_700_000_000 * 10**9
        self.last_answer: float = COMFORTABLE_STOP
        self.restart_next = False       # a 'restart' case came: an older step follows

    # -- messages ----------------------------------------------------------------------
    def message(self, snap: TrafficSnapshot, age_s: float | None = None) -> Any:
        msg = snapshot_to_msg(snap, TrafficState, VehicleState)
        age = float(self.rng.uniform(0.0, 0.3)) if age_s is None else age_s
        set_stamp(msg, self.now_ns - int(age * 1e9))
        return msg

    def pick(self, values: tuple) -> Any:
        return values[int(self.rng.integers(len(values)))]

    def ids(self, msg: Any) -> str:
        """Relabel ``msg`` with other ids: steps backwards, jumping, the next one, ..."""
        rng, cur = self.rng, self.loop.current
        r = rng.random()
        if r < 0.25:
            msg.step = min(cur.step + 1, U32)       # what the genuine next state will carry
        elif r < 0.4:
            msg.step = U32
        elif r < 0.55:
            msg.step = int(rng.integers(0, max(cur.step, 1)))
        elif r < 0.7:
            msg.step = int(min(cur.step + rng.integers(2, 10**6), U32))
        elif r < 0.8:
            msg.step = int(rng.integers(0, U32, endpoint=True))
        if rng.random() < 0.25:
            msg.episode_id = self.pick((0, U32, min(cur.episode_id + 1, U32),
                                        int(rng.integers(0, U32, endpoint=True))))
        return f'ep {msg.episode_id} step {msg.step}'

    def bad_values(self, msg: Any) -> str:
        rng, done = self.rng, []
        for _ in range(int(rng.integers(1, 4))):
            who = int(rng.integers(-1, len(msg.others)))
            v = msg.ego if who < 0 else msg.others[who]
            name = self.pick(FLOATS)
            r = rng.random()
            if r < 0.6:
                value = self.pick(BAD_FLOATS)
            elif r < 0.8:                                # just beyond, or at, the bound
                bound = PLAUSIBLE[name][1] * self.pick((1.0, -1.0))
                value = math.nextafter(bound, math.copysign(math.inf, bound)) \
                    if rng.random() < 0.5 else bound
            else:                                        # any magnitude, either sign
                value = float(rng.choice((-1, 1)) * 10.0 ** rng.uniform(-320, 308))
            setattr(v, name, float(value))
            done.append(f'{"ego" if who < 0 else f"others[{who}]"}.{name}={value!r}')
        return ', '.join(done)

    def bad_ints(self, msg: Any) -> str:
        rng = self.rng
        who = int(rng.integers(-1, len(msg.others)))
        v = msg.ego if who < 0 else msg.others[who]
        r = rng.random()
        if r < 0.4:
            v.route = int(self.pick((3, 4, 255, int(rng.integers(0, 256)))))
        elif r < 0.6:
            v.lane = int(rng.integers(0, 256))
        elif msg.others:                                # a duplicate id
            j = int(rng.integers(len(msg.others)))
            v.id = msg.ego.id if who < 0 or rng.random() < 0.3 else msg.others[j].id
            if who < 0:
                msg.others[j].id = msg.ego.id
        else:
            v.id = int(rng.integers(0, U32, endpoint=True))
        return f'{"ego" if who < 0 else f"others[{who}]"} route {v.route} lane {v.lane} ' \
            f'id {v.id}'

    def bad_layout(self, msg: Any) -> str:
        msg.layout = self.pick(('', 'Z', 'a', 'b', 'D', 'A ', ' A', 'AB', 'ABC', '\x00',
                                'é', 'A' * 1000, 'None', 'layout_A'))
        return f'layout {msg.layout[:12]!r}'

    def crowd(self, msg: Any) -> str:
        rng = self.rng
        if rng.random() < 0.3:
            msg.ego = random_vehicle(rng, 0)
        n = int(rng.integers(0, MAX_OTHERS + 1) if rng.random() < 0.9
                else rng.integers(MAX_OTHERS + 1, 1001))
        msg.others = [random_vehicle(rng, i + 1) for i in range(n)]
        return f'{n} vehicles'

    def extremes(self, msg: Any) -> str:
        """Values at the edges of the plausible range (usable ones reach the policy)."""
        rng = self.rng
        if rng.random() < 0.3:
            msg.ego = random_vehicle(rng, msg.ego.id)
        for v in [msg.ego, *msg.others]:
            for name in FLOATS:
                if rng.random() < 0.4:
                    bound = PLAUSIBLE[name][1]
                    if name in ('speed', 'length', 'width'):
                        value = self.pick((bound, 5e-324, 1e-300, math.nextafter(bound, 0)))
                    else:
                        value = self.pick((bound, -bound, 0.0, -0.0, 5e-324, -5e-324))
                    setattr(v, name, float(value))
        return 'extreme values'

    def bad_stamp(self, msg: Any) -> str:
        rng, r = self.rng, self.rng.random()
        if r < 0.45:                                   # stale: a little to decades old
            set_stamp(msg, self.now_ns - int(1e9 * self.pick(
                (0.501, 0.6, 1.0, 5.0, 3600.0, 86400.0 * 365, 86400.0 * 365 * 50,
                 float(rng.uniform(0.51, 100.0))))))
        elif r < 0.6:                                  # negative or zero stamps
            msg.header.stamp = Time(sec=int(self.pick((-2**31, -1, 0, -1000))),
                                    nanosec=int(rng.integers(0, U32, endpoint=True)))
        elif r < 0.9:                                  # ahead of the clock
            set_stamp(msg, self.now_ns + int(1e9 * self.pick(
                (0.501, 0.6, 2.0, 3600.0, 86400.0 * 365, float(rng.uniform(0.51, 100.0))))))
            if rng.random() < 0.2:
                msg.header.stamp = Time(sec=2**31 - 1, nanosec=U32)
        else:                                          # nanosec not normalised (ahead)
            msg.header.stamp = Time(sec=msg.header.stamp.sec, nanosec=U32)
        return f'stamp {msg.header.stamp.sec}.{msg.header.stamp.nanosec:09d}'

    def corrupt(self, raw: bytes) -> tuple[bytes, str]:
        rng, r = self.rng, self.rng.random()
        if r < 0.35:
            cut = int(rng.integers(0, len(raw)))
            return raw[:cut], f'truncated at {cut}/{len(raw)}'
        if r < 0.65:
            b = bytearray(raw)
            for _ in range(int(rng.integers(1, 9))):
                b[int(rng.integers(len(b)))] = int(rng.integers(256))
            return bytes(b), 'flipped bytes'
        if r < 0.8:
            n = int(rng.integers(0, 2000))
            return rng.integers(0, 256, n, dtype=np.uint8).tobytes(), f'{n} garbage bytes'
        if r < 0.88:
            return bytes(len(raw)), 'zeroed'
        if r < 0.94:
            return raw + rng.integers(0, 256, 64, dtype=np.uint8).tobytes(), 'trailing junk'
        other = serialize_message(AccelCommand(step=3, acceleration=math.nan, policy='x'))
        return self.pick((b'', other)), 'empty or another message type'

    # -- cases -------------------------------------------------------------------------
    def genuine(self) -> Case:
        loop = self.loop
        if loop.sent:
            loop.advance(self.last_answer)
        loop.sent = True
        snap = loop.current
        return Case(f'genuine ep {snap.episode_id} step {snap.step}', self.now_ns,
                    msg=self.message(snap), genuine=True)

    def next_case(self) -> Case:
        rng = self.rng
        self.now_ns += int(rng.integers(0, 50_000_000))
        r = rng.random()
        loop = self.loop
        if self.restart_next:
            # What a restarted simulator sends after its late step 0: a step the old one
            # passed (here an older state of the ongoing episode, as it looks to the core).
            self.restart_next = False
            snap = loop.history[int(rng.integers(1, len(loop.history) - 1))]
            return Case(f'after a restart: step {snap.step}', self.now_ns,
                        msg=self.message(snap))
        if 0.97 <= r and loop.sent and len(loop.history) > 2:
            # A restarted simulator's step 0 (same episode id), answered stale or future.
            self.restart_next = True
            age = self.pick((2.0, -2.0))
            return Case(f'restart: step 0 {age:+.0f} s old', self.now_ns,
                        msg=self.message(loop.history[0], age))
        if r < 0.3 or not loop.sent:
            self.now_ns += 100_000_000                   # the simulator's decision period
            return self.genuine()
        if r < 0.36:                                     # the current state again
            age = 0.0 if rng.random() < 0.5 else self.pick((0.2, 0.6, 10.0, -1.0))
            return Case('genuine again', self.now_ns, msg=self.message(loop.current, age))
        if r < 0.40:                                     # an older state of the episode
            snap = loop.history[int(rng.integers(len(loop.history)))]
            return Case(f'genuine step {snap.step} late', self.now_ns,
                        msg=self.message(snap))
        msg = self.message(loop.current)
        parts = []
        kinds = [self.bad_values, self.bad_ints, self.bad_layout, self.crowd, self.extremes,
                 self.bad_stamp]
        weights = np.array([0.35, 0.12, 0.06, 0.12, 0.12, 0.23])
        for i in rng.choice(len(kinds), size=int(rng.integers(1, 3)), p=weights):
            parts.append(kinds[i](msg))
        if rng.random() < 0.1:
            msg.sim_time = float(self.pick((math.nan, math.inf, -math.inf, BIG, -5.0)))
            parts.append(f'sim_time {msg.sim_time}')
        if rng.random() < 0.8:
            parts.append(self.ids(msg))
        else:                                            # a foreign episode, its own ids
            msg.episode_id = int(rng.integers(0, U32, endpoint=True))
            msg.step = int(self.pick((0, 1, U32, int(rng.integers(0, U32, endpoint=True)))))
            parts.append(f'foreign ep {msg.episode_id} step {msg.step}')
        cur = loop.current
        if not defects(msg) and abs(self.now_ns - stamp_ns(msg)) <= MAX_AGE * 1e9 and (
                msg.episode_id == cur.episode_id and not 0 < msg.step <= cur.step):
            # A usable state of the ongoing episode would be the state of that step, by the
            # table: keep the genuine run going, make it a state of another episode.
            msg.episode_id = (cur.episode_id + 1 + int(rng.integers(0, 1000))) % (U32 + 1)
            parts.append(f'usable: moved to ep {msg.episode_id}')
        what = '; '.join(parts)
        if r < 0.52:                                     # through bytes that are damaged
            raw, how = self.corrupt(serialize_message(msg))
            return Case(f'{how} of ({what})', self.now_ns, raw=raw)
        return Case(what, self.now_ns, msg=msg)


def run_planner_fuzz(policy: Policy, reference_policy: Policy, seed: int,
                     n: int) -> tuple[list[Command | None], dict[str, int]]:
    """Feed ``n`` inputs; check each answer; return the answers and how often each came."""
    rng = np.random.default_rng(seed)
    fuzz = StateFuzzer(rng)
    core = PlannerCore(policy, max_state_age=MAX_AGE, max_state_lead=MAX_LEAD)
    reference = PlannerCore(reference_policy, max_state_age=math.inf, max_state_lead=math.inf)
    last: Command | None = None                 # the model's answer to the last usable state
    restarted = False       # a stale or future step 0 of last's episode came after step 0
    answers: list[Command | None] = []
    seen = dict.fromkeys(('policy', 'invalid', 'malformed', 'stale', 'future', 'duplicate',
                          'older', 'genuine', 'genuine policy'), 0)
    cover = dict.fromkeys(('no other vehicle', 'over 64 vehicles', 'step 4294967295',
                           'negative stamp', 'non-finite', 'huge', 'restart'), 0)
    most = 0
    for i in range(n):
        case = fuzz.next_case()
        try:
            msg = case.msg
            if case.raw is not None:
                try:
                    msg = deserialize_message(case.raw, TrafficState)
                except Exception as exc:  # noqa: BLE001 - planner_node's own catch
                    cmd = core.on_malformed(len(case.raw), exc)
                    msg = None
            if msg is not None:
                cmd = core.on_message(msg, case.now_ns)
            # -- what the README table says -----------------------------------------
            if msg is None:
                expect, ids = 'malformed', ((last.episode_id, last.step + 1) if last
                                            else (0, 0))
            elif found := defects(msg):
                expect, ids = 'invalid', (msg.episode_id, msg.step)
            elif last is not None and msg.episode_id == last.episode_id and (
                    msg.step == last.step):
                expect, ids = 'duplicate', (msg.episode_id, msg.step)
            elif last is not None and msg.episode_id == last.episode_id and (
                    0 < msg.step < last.step) and not restarted:
                expect, ids = 'older', (msg.episode_id, msg.step)
            elif (case.now_ns - stamp_ns(msg) > MAX_AGE * 1e9
                  or stamp_ns(msg) - case.now_ns > MAX_LEAD * 1e9):
                expect = 'stale' if case.now_ns - stamp_ns(msg) > MAX_AGE * 1e9 else 'future'
                ids = (msg.episode_id, msg.step)
                if msg.step == 0 and last is not None and msg.episode_id == last.episode_id \
                        and last.step > 0:
                    # The table: after this, an older step is a restarted simulator's.
                    restarted = True
                    reference.on_state(snapshot_from_msg(msg), math.inf)
            else:
                expect, ids = 'policy', (msg.episode_id, msg.step)
            seen[expect] += 1
            if msg is not None:
                most = max(most, len(msg.others))
                cover['no other vehicle'] += not msg.others
                cover['over 64 vehicles'] += len(msg.others) > MAX_OTHERS
                cover['step 4294967295'] += msg.step == U32
                cover['negative stamp'] += msg.header.stamp.sec < 0
                values = [getattr(v, f) for v in (msg.ego, *msg.others[:MAX_OTHERS])
                          for f in FLOATS]
                cover['non-finite'] += not all(map(math.isfinite, values))
                cover['huge'] += any(1e150 <= abs(x) < math.inf for x in values)
            if expect == 'older':
                assert cmd is None, f'expected a drop, got {cmd}'
            else:
                assert cmd is not None, f'expected {expect}, got no answer'
                assert math.isfinite(cmd.acceleration), cmd
                assert ACTION_MIN <= cmd.acceleration <= ACTION_MAX, cmd
                assert (cmd.episode_id, cmd.step) == ids, (expect, ids, cmd)
            if expect == 'duplicate':
                assert cmd == last, f'a duplicate got {cmd}, the command sent was {last}'
            elif expect == 'policy':
                ref = reference.on_state(snapshot_from_msg(msg), 0.0)
                assert cmd.source == SOURCE_POLICY and cmd.reason == '', cmd
                assert cmd == ref, f'{cmd} but a core fed only the usable states says {ref}'
                cover['restart'] += restarted and msg.step < last.step
                last, restarted = cmd, False
            elif expect != 'older':
                assert cmd.source == SOURCE_FALLBACK, (expect, cmd)
                assert cmd.acceleration == COMFORTABLE_STOP, cmd
                assert cmd.reason.startswith(f'{expect}: '), (expect, cmd.reason)
                if expect == 'invalid':
                    assert any(t in cmd.reason for t in found), (found, cmd.reason)
            if case.genuine:
                seen['genuine'] += 1
                seen['genuine policy'] += expect == 'policy'
                fuzz.last_answer = cmd.acceleration if cmd is not None else COMFORTABLE_STOP
            answers.append(cmd)
        except Exception as exc:  # noqa: BLE001 - reported with the case that raised it
            raise _fail(f'planner fuzz ({policy.name})', i, case.what, exc) from exc
    s = core.stats
    assert s.states == n
    assert (s.policy_commands, s.duplicates, s.out_of_order) == (
        seen['policy'], seen['duplicate'], seen['older'])
    assert s.fallbacks == seen['invalid'] + seen['malformed'] + seen['stale'] + seen['future']
    seen.update(cover, most=most)
    return answers, seen


@pytest.fixture(scope='module', params=['rule_based', 't_maml_ddpg'])
def policies(request) -> tuple[Policy, Policy]:
    """Load the policy under test, and a second instance for the reference core."""
    return (load_policy(request.param, threads=1).policy,
            load_policy(request.param, threads=1).policy)


def test_planner_core_answers_every_random_or_malformed_state_as_documented(policies):
    _, seen = run_planner_fuzz(*policies, seed=SEED, n=N_STATES)
    # Every row of the table came up often; genuine states kept their policy answers.
    assert min(seen.values()) >= 50 and seen['most'] >= 900, seen
    assert seen['restart'] >= 50, seen      # a restart's older step was answered, not dropped
    assert seen['genuine policy'] >= 0.95 * seen['genuine'], seen


def test_planner_fuzz_is_reproducible():
    answers = [run_planner_fuzz(load_policy('rule_based').policy,
                                load_policy('rule_based').policy, seed=SEED + 1, n=600)[0]
               for _ in range(2)]
    assert answers[0] == answers[1]


# == simulator runner ======================================================================
BAD_ACCELS = (math.nan, math.inf, -math.inf, 1e154, -1e154, 1e308, -1e308, BIG, -BIG,
              -6.0, 3.0, -6.0 - 1e-7, 3.0 + 1e-7, -6.0 - 1e-5, 3.0 + 1e-5, -6.01, 3.01,
              100.0, -100.0, -0.0, 5e-324, -7.0, 4.0)


@dataclass
class Tally:
    """The model's counters of one episode."""

    steps: int = 0
    policy: int = 0      # commands applied that are not the planner's fallback
    fallback: int = 0    # comfortable stops (refused or missing command), planner fallbacks
    commands: int = 0    # commands received while the episode ran
    deciders: int = 0    # usable commands that decided their step (applied, or held)
    rejected: int = 0    # refused commands (non-finite, out of range), whatever their step
    duplicate: int = 0   # ignored: their step already had a command
    late: int = 0        # ignored: their step was driven without them, a superseded copy's
    mismatched: int = 0  # ignored: a step not reached yet, another episode


class CommandFuzzer:
    """Drives one SimRunner as sim_node does, with random commands, and checks each answer."""

    def __init__(self, mode: Mode, seed: int, episodes: int, p_reset: float = 0.001,
                 p_reset_done: float = 0.02) -> None:
        self.p_reset, self.p_reset_done = p_reset, p_reset_done
        self.rng = np.random.default_rng(seed)
        self.mode = mode
        self.runner = SimRunner(SimConfig(scenario=ScenarioConfig(layouts=LAYOUTS)),
                                seed=int(self.rng.integers(10**6)), num_episodes=episodes,
                                mode=mode, resend_s=1.0)
        self.applied: list[float] = []
        step = self.runner.env.step

        def recording_step(action: float) -> Any:
            self.applied.append(action)
            return step(action)
        self.runner.env.step = recording_step      # type: ignore[method-assign]
        self.now = 0.0                             # monotonic clock, s
        self.last_pub = -math.inf                  # when the current state went out
        self.clock_ns = 1_000 * 10**9              # the node's clock for header stamps
        self.stamps: list[tuple[int, int]] = []    # stamps of the current state's copies
        self.first: TrafficSnapshot | None = None  # the running episode's first state
        self.started = False
        self.done = False
        self.slot: Command | str | None = None     # realtime: what the next tick applies
        self.missed = 0
        self.tally = Tally()
        self.stepped: set[int] = set()             # steps of the running episode stepped
        self.commanded: set[int] = set()           # ... of them, driven by a command
        self.answered = False                      # a command decided the current step
        self.prev: Command | None = None
        self.trace: list[tuple] = []
        self.ended = 0

    # -- what sim_node does with a decision ----------------------------------------------
    def publish(self, snap: TrafficSnapshot, new_step: bool = True) -> None:
        self.clock_ns += int(self.rng.integers(1, 200_000_000))
        stamp = divmod(self.clock_ns, 10**9)
        self.runner.published(stamp, self.now)
        self.last_pub = self.now
        self.stamps = [stamp] if new_step else self.stamps + [stamp]

    def started_episode(self, d: Decision, index: int) -> None:
        assert d.start is not None
        start = d.start
        assert start.state.step == 0 and start.state.episode_id == index, start.state
        assert start.result.outcome == Outcome.STARTED
        assert start.result.seed == self.runner.base_seed + index
        expected = IntersectionEnv(self.runner.env.config).reset(
            seed=start.result.seed, options={'episode_id': index})[0]
        assert start.state == expected, 'an episode did not start as its seed says'
        self.first, self.tally, self.stepped, self.commanded = start.state, Tally(), set(), set()
        self.slot, self.started, self.answered = None, True, False
        self.publish(start.state)

    def check_counts(self, res: Any) -> None:
        t = self.tally
        assert (res.fallback_steps, res.rejected_commands, res.duplicate_commands,
                res.late_commands, res.mismatched_commands) == (
                    t.fallback, t.rejected, t.duplicate, t.late, t.mismatched), (res, t)
        # Each command of a running episode is counted once, as what it was.
        assert t.commands == t.deciders + t.rejected + t.duplicate + t.late + t.mismatched
        assert t.steps == t.policy + t.fallback

    def check_step(self, d: Decision, before: TrafficSnapshot, accel: float,
                   policy_cmd: bool, n_applied: int, commanded: bool) -> None:
        """Check one step from ``before`` with ``accel``; update the model."""
        assert d.kind is Kind.STEP, d
        assert len(self.applied) == n_applied + 1, 'the simulator stepped more than once'
        a = self.applied[-1]
        assert math.isfinite(a) and ACTION_MIN - TOL <= a <= ACTION_MAX + TOL, a
        assert a == accel, f'applied {a}, the table says {accel}'
        assert before.step not in self.stepped, f'step {before.step} stepped twice'
        self.stepped.add(before.step)
        if commanded:
            self.commanded.add(before.step)
        self.answered = False
        assert d.state is not None and d.state.episode_id == before.episode_id
        assert d.state.step == before.step + 1, (before.step, d.state.step)
        # The ego's acceleration as the engine reports it (float noise of 1 ulp or so).
        assert ACTION_MIN - TOL <= d.state.ego.acceleration <= ACTION_MAX + TOL
        t = self.tally
        t.steps += 1
        if policy_cmd:
            t.policy += 1
        else:
            t.fallback += 1
        res = self.runner.result if d.ended is None else d.ended
        assert res is not None
        self.check_counts(res)
        self.publish(d.state)
        if d.ended is None:
            assert d.start is None and not d.finished
            return
        self.ended += 1
        assert d.ended.outcome in (Outcome.PASSED, Outcome.COLLISION, Outcome.TIMEOUT)
        assert d.ended.steps == t.steps == d.state.step, (d.ended, t)
        assert d.ended.episode_id == before.episode_id
        if d.finished:
            assert d.start is None
            self.done = True
        else:
            self.started_episode(d, before.episode_id + 1)

    # -- events --------------------------------------------------------------------------
    def pick(self, values: tuple) -> Any:
        return values[int(self.rng.integers(len(values)))]

    def command(self) -> Command:
        rng, snap = self.rng, self.runner.snapshot
        if self.prev is not None and rng.random() < 0.1:
            return self.prev                                 # the same message again
        ep, step = (snap.episode_id, snap.step) if snap is not None else (0, 0)
        r = rng.random()
        if r < 0.15:
            step = int(self.pick((step + 1, step - 1, step + 2, 0, U32, -1, step + 1000,
                                  int(rng.integers(0, U32, endpoint=True)))))
        elif r < 0.22:
            ep = int(self.pick((ep + 1, ep - 1, U32, -1,
                                int(rng.integers(0, U32, endpoint=True)))))
        r = rng.random()          # mostly usable, often forward (episodes that end)
        accel = float(rng.uniform(0.5, ACTION_MAX) if r < 0.4
                      else rng.uniform(ACTION_MIN, ACTION_MAX) if r < 0.7
                      else self.pick(BAD_ACCELS))
        r = rng.random()
        source = SOURCE_POLICY if r < 0.7 else SOURCE_FALLBACK if r < 0.9 else int(
            self.pick((2, 7, 255, -1, 2**31)))
        r = rng.random()
        if r < 0.8 and self.stamps:
            stamp: tuple[int, int] | None = self.stamps[-1]  # answers the latest copy
        elif r < 0.9 and self.stamps:
            stamp = self.stamps[int(rng.integers(len(self.stamps)))]
        elif r < 0.95:
            stamp = self.pick(((-1, 0), (2**31 - 1, U32), (0, 0)))
        else:
            stamp = None
        policy = self.pick(('actor', 'actor', '', 'x' * 500, '\x00é', 'rule_based'))
        return Command(ep, step, accel, source, policy, '' if source == SOURCE_POLICY
                       else 'stale: garbage', stamp)

    def classify(self, cmd: Command, cur: TrafficSnapshot) -> Ignored | None:
        """Why the runner ignores ``cmd`` in the running episode (None: it is the answer)."""
        if (cmd.episode_id, cmd.step) == (cur.episode_id, cur.step):
            if self.answered:
                return Ignored.DUPLICATE
            if self.mode is Mode.LOCKSTEP and cmd.fallback and cmd.stamp != self.stamps[-1]:
                return Ignored.LATE                # answers a superseded copy of the state
            return None
        if cmd.episode_id == cur.episode_id and 0 <= cmd.step < cur.step:
            return Ignored.DUPLICATE if cmd.step in self.commanded else Ignored.LATE
        return Ignored.LATE if cmd.episode_id < cur.episode_id else Ignored.MISMATCHED

    def on_command(self, cmd: Command) -> Decision:
        runner, before = self.runner, self.runner.snapshot
        n_applied = len(self.applied)
        d = runner.on_command(cmd)
        self.prev = cmd
        if self.done or not self.started or before is None:
            assert (d.kind, d.ignored, d.state) == (Kind.IGNORE, Ignored.IDLE, None), d
            assert len(self.applied) == n_applied
            return d
        t = self.tally
        t.commands += 1
        why = self.classify(cmd, before)
        usable = math.isfinite(cmd.acceleration) and (
            ACTION_MIN - TOL <= cmd.acceleration <= ACTION_MAX + TOL)
        if not usable:
            t.rejected += 1
            assert d.rejected.startswith(f'step {cmd.step}: '), d
        if why is not None:
            assert (d.kind, d.ignored, d.state) == (Kind.IGNORE, why, None), (why, d)
            assert bool(d.rejected) is not usable, d
            if usable:
                setattr(t, why.value, getattr(t, why.value) + 1)
            assert len(self.applied) == n_applied
        elif not usable:                           # refused: the step's comfortable stop
            self.answered = True
            if self.mode is Mode.LOCKSTEP:
                self.check_step(d, before, COMFORTABLE_STOP, False, n_applied, True)
            else:
                assert d.kind is Kind.REJECT and d.state is None, d
                self.slot = 'refused'
        else:
            self.answered = True
            t.deciders += 1
            if self.mode is Mode.REALTIME:
                assert d.kind is Kind.HOLD, d
                self.slot = cmd
            else:
                self.check_step(d, before, cmd.acceleration, not cmd.fallback, n_applied, True)
        if d.kind is not Kind.STEP:
            assert len(self.applied) == n_applied
        assert runner.result is not None
        self.check_counts(runner.result)
        return d

    def on_tick(self) -> Decision:
        before, n_applied = self.runner.snapshot, len(self.applied)
        d = self.runner.on_tick()
        if self.done or not self.started:
            assert d.kind is Kind.WAIT and len(self.applied) == n_applied, d
            return d
        assert before is not None
        slot, self.slot = self.slot, None
        if slot is None:
            self.missed += 1
            assert d.missed == self.missed, (d.missed, self.missed)
            self.check_step(d, before, COMFORTABLE_STOP, False, n_applied, False)
        elif slot == 'refused':
            assert d.missed == 0, 'a refused command is not a missing one'
            self.check_step(d, before, COMFORTABLE_STOP, False, n_applied, True)
        else:
            assert isinstance(slot, Command)
            self.check_step(d, before, slot.acceleration, not slot.fallback, n_applied, True)
        return d

    def on_resend_check(self) -> Decision:
        self.now += float(self.rng.uniform(0.0, 0.4))
        d = self.runner.on_resend_check(self.now)
        due = self.started and not self.done and self.now - self.last_pub >= 1.0
        if not due:
            assert d.kind is Kind.WAIT, d
            return d
        assert d.kind is Kind.RESEND and d.state == self.runner.snapshot, d
        self.publish(d.state, new_step=False)
        return d

    def on_reset(self) -> Decision:
        index = max(self.runner.episode_index, 0)
        d = self.runner.on_reset()
        assert d.kind is Kind.START, d
        self.done = False                          # the restarted episode runs again
        self.started_episode(d, index)
        return d

    def event(self) -> tuple[str, Callable[[], Decision]]:
        """Draw the next event: what it is, and the call that makes it happen."""
        r = self.rng.random()
        if r < (self.p_reset_done if self.done else self.p_reset):
            return 'reset', self.on_reset
        if not self.started and r < 0.05:
            return 'start', self.on_start
        if self.mode is Mode.REALTIME and r < 0.3:
            return 'tick', self.on_tick
        if self.mode is Mode.LOCKSTEP and r < 0.1:
            return 'resend check', self.on_resend_check
        cmd = self.command()
        return f'command {cmd}', lambda: self.on_command(cmd)

    def on_start(self) -> Decision:
        d = self.runner.on_start()
        self.started_episode(d, 0)
        return d

    def run(self, n_commands: int) -> list[tuple]:
        """Feed events until ``n_commands`` commands went in; return what came out."""
        i = commands = 0
        while commands < n_commands:
            what, call = self.event()
            try:
                d = call()
            except Exception as exc:  # noqa: BLE001 - reported with the case that raised it
                raise _fail(f'runner fuzz ({self.mode.value})', i, what, exc) from exc
            commands += what.startswith('command')
            self.trace.append((what, d.kind.value, d.reason, d.rejected, d.missed, d.state,
                               d.ended and d.ended.as_dict(), d.start and d.start.state,
                               d.ignored and d.ignored.value))
            i += 1
        return self.trace


@pytest.mark.parametrize('mode', [Mode.LOCKSTEP, Mode.REALTIME])
def test_sim_runner_answers_every_random_command_as_documented(mode):
    fuzz = CommandFuzzer(mode, SEED, episodes=0)
    trace = fuzz.run(N_COMMANDS)
    kinds = {k: sum(t[1] == k for t in trace) for k in ('ignore', 'step', 'reject', 'hold')}
    rejected = sum(bool(t[3]) for t in trace)
    assert fuzz.ended >= 5 and kinds['ignore'] >= 1000 and kinds['step'] >= 1000, kinds
    assert rejected >= 1000 and sum(t[0] == 'reset' for t in trace) >= 2
    ignored = {k.value: sum(t[8] == k.value for t in trace) for k in Ignored
               if k is not Ignored.IDLE}         # idle: the test after the last episode
    assert min(ignored.values()) >= 100, ignored
    if mode is Mode.REALTIME:
        assert kinds['reject'] >= 300 and kinds['hold'] >= 1000, kinds
    # The same seed gives the same run.
    assert CommandFuzzer(mode, SEED, episodes=0).run(N_COMMANDS) == trace


@pytest.mark.parametrize('mode', [Mode.LOCKSTEP, Mode.REALTIME])
def test_sim_runner_fuzz_past_the_last_episode_and_resets(mode):
    """Two episodes: commands after the last one are ignored; a reset runs it again."""
    fuzz = CommandFuzzer(mode, SEED + 2, episodes=2, p_reset=0.0, p_reset_done=0.01)
    trace = fuzz.run(5_000)
    resets = [i for i, t in enumerate(trace) if t[0] == 'reset']
    assert fuzz.ended >= 3 and resets, (fuzz.ended, resets)
    assert sum(t[2] == 'all episodes are done' for t in trace) >= 100
