"""A safety gate around any policy, built on the rule's conflict-zone occupancy prediction.

The policy proposes an acceleration; the gate checks it against a prediction of when each
environmental vehicle occupies its conflict zone with the ego path (the gap-acceptance
rule's: constant speed, a vehicle stopped short of its zone never arrives), widened by
``margin_before`` / ``margin_after``: the *unsafe window* of that zone.

* **Speed cap.** The gate's predictions assume the ego never drives faster than
  ``speed_cap`` while a conflict is pending, so a proposal that would exceed it is capped.
* **Entering.** The ego's occupancy of each pending zone under the proposal is predicted
  with the proposal held (accelerating up to the cap, or braking to a stop). If it would be
  in a zone inside that zone's unsafe window, the proposal is vetoed: when the ego is not
  inside a pending zone and can still stop before the first one ahead (no harder than
  ``max_brake``, with a period's travel to spare), it gets the rule's stop command there,
  or the proposal if that brakes harder.
* **Never held inside.** Otherwise (the ego is inside a zone, or too fast to stop before
  it) the vetoed proposal is replaced by accelerating out of the conflict, up to the cap:
  the gate never keeps a stopped ego in a conflict zone.

A clear road (no pending conflict) is never vetoed. Every veto carries a one-line reason.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, replace
from typing import Any

from intersection_sim.layout import ConflictZone
from intersection_sim.reward import ACTION_MAX, ACTION_MIN
from intersection_sim.state import GATE_REASON_PREFIX as GATE
from intersection_sim.state import TrafficSnapshot
from tmaml_planner.rule_based import occupancy

MARGIN_RANGE = (0.0, 10.0)
"""s: the margins a deployment or a training run may set (planner_node, the launcher,
bag_eval, gate_eval.py, training)."""
GATE_MARGINS = ('margin_before', 'margin_after')
"""The :class:`GateConfig` fields a deployment sets, and so the only ones training may vary."""


def check_margin(name: str, value: float) -> float:
    """Return ``value`` when it is a margin a deployment may set (:data:`MARGIN_RANGE`).

    Raises:
        ValueError: naming ``name`` (the option or parameter the value came from).
    """
    lo, hi = MARGIN_RANGE
    if not (math.isfinite(value) and lo <= value <= hi):
        raise ValueError(f'{name} must be in [{lo:g}, {hi:g}] s, got {value}')
    return value


@dataclass(frozen=True)
class GateConfig:
    """Parameters of the gate (SI units).

    Attributes:
        margin_before: s the ego must be clear of a zone before a vehicle enters it.
        margin_after: s after the vehicle has left it.
        speed_cap: m/s the ego may reach while a conflict is pending.
        clear_accel: m/s^2 towards the cap when the ego must clear a zone.
        max_brake: m/s^2, the hardest braking the gate plans with to stop before a zone.
        stop_margin: m between the ego's front and the zone where it stops.
        min_speed: m/s, a vehicle slower than this short of its zone is taken as waiting.
        dt: s, decision period (for the cap).
    """

    margin_before: float = 1.0
    margin_after: float = 0.5
    speed_cap: float = 10.0
    clear_accel: float = ACTION_MAX
    max_brake: float = -ACTION_MIN
    stop_margin: float = 1.0
    min_speed: float = 0.5
    dt: float = 0.1


@dataclass(frozen=True)
class GateDecision:
    """What the gate did with one proposal.

    Attributes:
        acceleration: the command to send, m/s^2.
        vetoed: whether it differs from the proposal.
        reason: one line on why (empty when not vetoed).
    """

    acceleration: float
    vetoed: bool = False
    reason: str = ''


def _decision(proposal: float, accel: float, reason: str) -> GateDecision:
    """Return ``accel`` as the decision: a veto (with ``reason``) only if it differs."""
    vetoed = accel != proposal
    return GateDecision(accel, vetoed, reason if vetoed else '')


def arrival_time(d: float, v: float, a: float, v_cap: float) -> float:
    """Return the time to travel ``d`` m from speed ``v`` holding acceleration ``a``.

    Speed rises to at most ``v_cap`` (or stays at ``v`` when already above it) and falls to
    at most 0: ``inf`` when the ego stops first.
    """
    if d <= 0.0:
        return 0.0
    v = max(v, 0.0)
    if a > 1e-9 and v < v_cap:
        t_acc = (v_cap - v) / a
        d_acc = v * t_acc + 0.5 * a * t_acc * t_acc
        if d <= d_acc:
            return (-v + math.sqrt(v * v + 2.0 * a * d)) / a
        return t_acc + (d - d_acc) / v_cap
    if a < -1e-9:
        b = -a
        if d >= v * v / (2.0 * b):
            return math.inf
        return (v - math.sqrt(max(v * v - 2.0 * b * d, 0.0))) / b
    return d / v if v > 1e-9 else math.inf


@dataclass(frozen=True)
class _Conflict:
    vehicle_id: int
    zone: ConflictZone
    window: tuple[float, float]        # s from now: the zone's unsafe window


class SafetyGate:
    """Vetoes proposals that enter or stay in a conflict zone inside its unsafe window."""

    def __init__(self, config: GateConfig | None = None) -> None:
        """Create the gate (stateless: one instance serves every episode)."""
        self.config = config or GateConfig()

    def conflicts(self, snap: TrafficSnapshot) -> list[_Conflict]:
        """Return the pending conflicts with their unsafe windows.

        The rule's occupancy prediction (:func:`~tmaml_planner.rule_based.occupancy`),
        widened by the margins; a vehicle waiting short of its zone holds none.
        """
        cfg = self.config
        return [_Conflict(occ.vehicle_id, occ.zone, (occ.t_in - cfg.margin_before,
                                                     occ.t_out + cfg.margin_after))
                for occ in occupancy(snap, cfg.min_speed) if math.isfinite(occ.t_in)]

    def _violations(self, snap: TrafficSnapshot, conflicts: list[_Conflict],
                    accel: float) -> list[tuple[_Conflict, float, float]]:
        ego = snap.ego
        front, rear = ego.path_s + 0.5 * ego.length, ego.path_s - 0.5 * ego.length
        cap = max(self.config.speed_cap, ego.speed)
        bad = []
        for c in conflicts:
            e_in = arrival_time(c.zone.ego_in - front, ego.speed, accel, cap)
            e_out = arrival_time(c.zone.ego_out - rear, ego.speed, accel, cap)
            start, end = c.window
            if e_in < end and start < e_out:
                bad.append((c, e_in, e_out))
        return bad

    def filter(self, snap: TrafficSnapshot, proposal: float) -> GateDecision:
        """Return the command for ``proposal`` (m/s^2) in the state ``snap``."""
        cfg = self.config
        ego = snap.ego
        conflicts = self.conflicts(snap)
        if not conflicts or not math.isfinite(proposal):
            return GateDecision(proposal)
        a = min(max(proposal, ACTION_MIN), ACTION_MAX)
        cap_accel = (cfg.speed_cap - ego.speed) / cfg.dt
        reason = ''
        if a > cap_accel:
            a = max(cap_accel, ACTION_MIN)
            reason = f'{GATE}speed capped at {cfg.speed_cap:g} m/s (a conflict is pending)'
        bad = self._violations(snap, conflicts, a)
        if not bad:
            return _decision(proposal, a, reason)
        c, e_in, e_out = bad[0]
        what = (f'vehicle {c.vehicle_id} holds its zone from {c.window[0]:.1f} s to '
                f'{c.window[1]:.1f} s; the proposal {proposal:.2f} m/s^2 would be in it from '
                f'{e_in:.1f} s to {e_out:.1f} s')
        front, rear = ego.path_s + 0.5 * ego.length, ego.path_s - 0.5 * ego.length
        inside = any(front > k.zone.ego_in and rear < k.zone.ego_out for k in conflicts)
        ahead = [k.zone.ego_in for k in conflicts if k.zone.ego_in >= front]
        if not inside and ahead:
            to_zone = min(ahead) - front
            # Stopping must leave a period's travel to spare: a stop planned to the last
            # centimetre overshoots into the zone, and a stopped ego inside must clear it.
            room = max(to_zone - ego.speed * cfg.dt, 0.0)
            if ego.speed < 0.05 or ego.speed ** 2 <= 2.0 * cfg.max_brake * room:
                stop = min(a, self._stop_command(ego.speed, max(to_zone - cfg.stop_margin,
                                                             0.0)))
                return _decision(proposal, stop, f'{GATE}stop before the zone: {what}')
        go = max(a, min(cfg.clear_accel, max(cap_accel, 0.0), ACTION_MAX))
        return _decision(proposal, go, f'{GATE}clear the zone: {what}')

    def _stop_command(self, v: float, gap: float) -> float:
        """Return the rule's braking towards a stop ``gap`` m ahead (never accelerating).

        At the stop point (``gap`` about 0) it stops within one period: the rule's own
        braking fades with the speed there and would let the ego creep into the zone.
        """
        if v <= 1e-3:
            return 0.0
        if gap <= 0.05:
            return max(-v / self.config.dt, ACTION_MIN)
        target = min(v, math.sqrt(2.0 * 1.5 * gap))
        accel = min(1.5 * (target - v), -v * v / (2.0 * max(gap, 0.2)))
        return max(min(accel, 0.0), ACTION_MIN)


def trained_gate(metadata: Mapping[str, Any]) -> GateConfig | None:
    """Return the gate a policy checkpoint's actor was trained behind (None: trained ungated).

    Read from the checkpoint's ``train_config`` (``train_gate`` and its ``gate`` margins; a
    checkpoint from before the margins could be set was trained behind the defaults). An
    actor adapted from such a run (``source`` 'adapted') inherits its gate. None for a
    checkpoint without a training configuration (a rule) and for a bag-trained actor
    (``source`` 'bags'): bag training learns from the recorded commands and runs no gate.

    Raises:
        ValueError: ``train_config`` records a gate that is not a mapping of margins in
            :data:`MARGIN_RANGE`.
    """
    cfg = metadata.get('train_config')
    if (metadata.get('source') == 'bags' or not isinstance(cfg, Mapping)
            or not cfg.get('train_gate')):
        return None
    margins = cfg.get('gate', {})
    if not isinstance(margins, Mapping):
        raise ValueError(f"train_config.gate must be a mapping of the gate's fields, got "
                         f'{margins!r}')
    try:
        values = {k: float(margins[k]) for k in GATE_MARGINS if k in margins}
    except (TypeError, ValueError):
        raise ValueError(f'train_config.gate: margins must be numbers, got {dict(margins)}'
                         ) from None
    for k, v in values.items():
        check_margin(f'train_config.gate.{k}', v)
    return GateConfig(**values)


def deployed_gate(configured: GateConfig, trained: GateConfig | None,
                  as_trained: bool = True) -> GateConfig:
    """Return the gate a policy runs behind: ``configured``, or the margins it was trained with.

    With ``as_trained`` a policy trained behind the gate (``trained``, from
    :func:`trained_gate`) runs behind that gate's margins, and ``configured`` (the
    deployment's margins: planner_node's ``gate_margin_*_s``) holds for every policy trained
    without it. Without ``as_trained`` every policy runs behind ``configured``. Only the
    margins (:data:`GATE_MARGINS`) come from training; the other fields are ``configured``'s.
    """
    if not as_trained or trained is None:
        return configured
    return replace(configured, **{k: getattr(trained, k) for k in GATE_MARGINS})


def _exact(value: float) -> str:
    """``value`` short (``0``, ``0.5``), but never rounded: what to set to match it exactly."""
    short = f'{value:g}'
    return short if float(short) == value else repr(value)


def deployment_warning(name: str, trained: GateConfig | None,
                       deployed: GateConfig | None) -> str | None:
    """Return why policy ``name`` does not run as it was trained, or None when it does.

    A policy trained behind the gate has learned to rely on it (ungated, the learning grid's
    gate-trained runs collide in about a fifth of the scenarios), so running it without the
    gate, or behind other margins, is a deployment it was never trained or measured for. A
    policy trained without the gate runs behind any gate as measured.
    """
    if trained is None:
        return None
    want = ' '.join(f'gate_{k}_s:={_exact(getattr(trained, k))}' for k in GATE_MARGINS)
    was = f'margins {trained.margin_before:g} s / {trained.margin_after:g} s'
    if deployed is None:
        return (f'policy {name!r} was trained behind the safety gate ({was}) and runs here '
                f'without it: it has learned to rely on the gate and is unsafe without it; set '
                f'safety_gate:=true {want}')
    if any(getattr(deployed, k) != getattr(trained, k) for k in GATE_MARGINS):
        return (f'policy {name!r} was trained behind the safety gate with {was} and runs '
                f'here behind margins {deployed.margin_before:g} s / '
                f'{deployed.margin_after:g} s; set {want}')
    return None
