"""The planner's logic without ROS: input checks, frame buffer, policy, fallbacks.

Defined behaviour for every input (DESIGN.md section 9):

* valid state, new step: frame pushed, policy run, ``SOURCE_POLICY`` command; with a
  :class:`~tmaml_planner.safety_gate.SafetyGate`, the policy's proposal goes through it
  first, and a vetoed one is sent as the gate's command with the gate's ``reason``
  (counted in ``vetoes``);
* new episode id, or step 0 of the current id (a restarted simulator): buffer and policy
  reset first;
* the same (episode, step) again: the command already sent is sent again, unchanged;
* an older step of the current episode: dropped (no command), counted; except after a
  stale or future-stamped step 0 of that episode (a restarted simulator whose first
  state came too late): the older step that follows is its step, and starts afresh;
* invalid input (malformed, non-finite, implausible, unknown layout), a stale stamp, a stamp
  too far ahead of the clock, or a non-finite policy output: a comfortable stop marked
  ``SOURCE_FALLBACK`` with the reason; the next good state is used normally.

Only a usable state (valid and fresh) moves the planner's current (episode, step): an
invalid, stale or future-stamped state is answered but leaves it where it was, so one bad
message carrying a huge step cannot make the genuine states that follow look old, and a
garbage message labelled "last step + 1" cannot turn the genuine state of that step into a
duplicate.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

from intersection_sim.conversions import InvalidMessageError, snapshot_from_msg
from intersection_sim.state import (
    COMFORTABLE_STOP,
    SOURCE_FALLBACK,
    SOURCE_POLICY,
    Command,
    TrafficSnapshot,
)
from tmaml_planner.features import FrameBuffer, make_frame_ids
from tmaml_planner.policies import Policy
from tmaml_planner.safety_gate import SafetyGate, deployment_warning


def stamp_age(now_ns: int, sec: int, nanosec: int) -> float:
    """Return how old a header stamp ``(sec, nanosec)`` is at clock time ``now_ns``, in s.

    Any integers are accepted (a negative or absurd stamp gives a huge age, then a stale
    fallback, never an exception); negative ages are stamps ahead of the clock.
    """
    return (int(now_ns) - (int(sec) * 1_000_000_000 + int(nanosec))) * 1e-9


@dataclass
class PlannerStats:
    """Counters the node reports."""

    states: int = 0
    policy_commands: int = 0
    fallbacks: int = 0
    duplicates: int = 0
    out_of_order: int = 0
    resets: int = 0
    vetoes: int = 0
    reasons: dict[str, int] = field(default_factory=dict)


class PlannerCore:
    """Turns traffic states into commands; one instance per planner node."""

    def __init__(self, policy: Policy, max_state_age: float = 0.5,
                 fallback_accel: float = COMFORTABLE_STOP,
                 max_state_lead: float = 0.5, gate: SafetyGate | None = None) -> None:
        """Create the core around ``policy``.

        Args:
            policy: the decision policy.
            max_state_age: s, a state whose stamp is older than this is stale.
            fallback_accel: m/s^2, the comfortable-stop command.
            max_state_lead: s, a state stamped further than this ahead of the clock is
                suspect (a clock that jumped) and gets a fallback too.
            gate: the safety gate around the policy (None: the policy's output as it is).
        """
        self.policy = policy
        self.max_state_age = max_state_age
        self.max_state_lead = max_state_lead
        self.fallback_accel = fallback_accel
        self.gate = gate
        self.buffer = FrameBuffer(policy.k, policy.stable_slots)
        self.stats = PlannerStats()
        self._last: Command | None = None
        # A step 0 of the current episode was answered stale or future: the simulator may
        # have restarted, so an older step than the last answered is not out of order.
        self._restarted = False

    def deployment_warning(self) -> str | None:
        """Why the policy does not run here as it was trained, or None.

        A policy trained behind the safety gate (its checkpoint says so) should run behind
        that gate with the same margins (:func:`~tmaml_planner.safety_gate.deployment_warning`);
        a policy without a ``trained_gate`` attribute counts as trained ungated.
        """
        return deployment_warning(self.policy.name, getattr(self.policy, 'trained_gate', None),
                                  None if self.gate is None else self.gate.config)

    def set_policy(self, policy: Policy) -> None:
        """Swap the policy between two states.

        With the same ``k`` and slot stacking the frame buffer is kept: the new policy's next
        state is the one it would have seen had it run since the episode start. With another
        ``k`` (or ``stable_slots``) the next state starts a fresh buffer (padded by repeating
        that state's frame).
        """
        if (policy.k, policy.stable_slots) != (self.buffer.k, self.buffer.stable_slots):
            self.buffer = FrameBuffer(policy.k, policy.stable_slots)
        self.policy = policy
        self.policy.reset()

    def _fallback(self, episode_id: int, step: int, reason: str, *,
                  current: bool = False) -> Command:
        """Return a comfortable stop; with ``current`` it answers a usable state (its step)."""
        self.stats.fallbacks += 1
        key = reason.split(':')[0]
        self.stats.reasons[key] = self.stats.reasons.get(key, 0) + 1
        cmd = Command(episode_id, step, self.fallback_accel, SOURCE_FALLBACK,
                      self.policy.name, reason)
        if current:
            self._last = cmd
        return cmd

    def on_invalid(self, reason: str, episode_id: int | None = None,
                   step: int | None = None) -> Command:
        """Answer a state that could not be used (or the step after the last one).

        Without ids (undecodable bytes) the fallback is labelled with the step after the
        last usable one; either way the current step does not move.
        """
        self.stats.states += 1
        if episode_id is None or step is None:
            last = self._last
            episode_id = last.episode_id if last else 0
            step = last.step + 1 if last else 0
        return self._fallback(episode_id, step, reason)

    def on_malformed(self, nbytes: int, error: object) -> Command:
        """Answer ``nbytes`` of a serialized state that could not be decoded (``error``)."""
        return self.on_invalid(f'malformed: cannot deserialise {nbytes} bytes ({error})')

    def on_message(self, msg: Any, now_ns: int) -> Command | None:
        """Answer a received ``tmaml_msgs/TrafficState`` at clock time ``now_ns``.

        What planner_node does with every decoded message: an invalid one (see
        :func:`~intersection_sim.conversions.snapshot_from_msg`) gets an ``invalid: ...``
        fallback labelled with the message's own ids; a valid one goes to :meth:`on_state`
        with the age of its header stamp. ``None``: an older step, dropped.
        """
        try:
            snap = snapshot_from_msg(msg)
        except InvalidMessageError as exc:
            return self.on_invalid(f'invalid: {exc}', int(msg.episode_id), int(msg.step))
        stamp = msg.header.stamp
        return self.on_state(snap, stamp_age(now_ns, stamp.sec, stamp.nanosec))

    def on_state(self, snap: TrafficSnapshot, age: float = 0.0) -> Command | None:
        """Answer a decoded, validated state whose stamp is ``age`` seconds old."""
        self.stats.states += 1
        last = self._last
        if last is not None and snap.episode_id == last.episode_id:
            # The same step again gets the same answer. (A copy answered stale before is not
            # the last answer: a fresh copy, a simulator's resend, is answered on its own.)
            if snap.step == last.step:
                self.stats.duplicates += 1
                return last
            if 0 < snap.step < last.step and not self._restarted:
                self.stats.out_of_order += 1
                return None
        stale = not math.isfinite(age) or age > self.max_state_age
        if stale or age < -self.max_state_lead:
            # Without this, a restarted simulator whose step 0 came late (a loaded machine)
            # would have every later step dropped as older than the dead one's last.
            self._restarted |= (snap.step == 0 and last is not None
                                and snap.episode_id == last.episode_id and last.step > 0)
            why = (f'stale: state is {age:.3f} s old (limit {self.max_state_age:.3f} s)'
                   if stale else f'future: state is stamped {-age:.3f} s ahead of the clock '
                                 f'(limit {self.max_state_lead:.3f} s)')
            return self._fallback(snap.episode_id, snap.step, why)
        self._restarted = False
        new_episode = (self.buffer.episode_id != snap.episode_id or snap.step == 0
                       or (last is not None and snap.step < last.step))
        if new_episode:
            self.buffer.reset()
            self.policy.reset()
            self.stats.resets += 1
        frame, ids = make_frame_ids(snap)
        state = self.buffer.push(frame, snap.episode_id, ids)
        accel = self.policy.act(snap, state)
        if not math.isfinite(accel):
            return self._fallback(snap.episode_id, snap.step,
                                  f'policy: non-finite output {accel!r}', current=True)
        reason = ''
        if self.gate is not None:
            decision = self.gate.filter(snap, float(accel))
            if decision.vetoed:
                accel, reason = decision.acceleration, decision.reason
                self.stats.vetoes += 1
        cmd = Command(snap.episode_id, snap.step, float(accel), SOURCE_POLICY,
                      self.policy.name, reason)
        self.stats.policy_commands += 1
        self._last = cmd
        return cmd
