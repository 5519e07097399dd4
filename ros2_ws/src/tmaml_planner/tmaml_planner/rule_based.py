"""Rule-based gap acceptance, after Autoware's intersection module (longitudinal only).

Each environmental vehicle with a pending conflict gets a predicted occupancy window of
its conflict zone from constant-speed extrapolation, widened by ``margin_before`` and
``margin_after`` (Autoware: 3 s / 2 s when the ego is not prioritised). The ego's window
assumes it accelerates to ``go_speed``. If no window overlaps for ``safe_duration``
seconds in a row the ego goes; otherwise it stops before its first conflict zone. Past
the pass-judge line (where stopping would need more than ``judge_decel``) it commits.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, fields
from pathlib import Path

from intersection_sim.layout import ConflictZone, get_layout
from intersection_sim.reward import ACTION_MAX, ACTION_MIN
from intersection_sim.state import TrafficSnapshot


@dataclass(frozen=True)
class GapAcceptanceConfig:
    """Parameters of the gap-acceptance policy (SI units)."""

    margin_before: float = 3.0    # s
    margin_after: float = 2.0     # s
    safe_duration: float = 0.5    # s of continuous safety before GO
    go_speed: float = 6.0         # m/s, target speed through the intersection
    go_accel: float = 2.0         # m/s^2
    approach_speed: float = 4.0   # m/s, cruise towards the stop point while not cleared
    stop_margin: float = 1.0      # m, front bumper before the conflict zone
    judge_decel: float = 2.8      # m/s^2, pass-judge braking
    min_speed: float = 0.5        # m/s, floor for arrival-time estimates
    gain: float = 1.5             # 1/s, speed-tracking gain
    dt: float = 0.1               # s, decision period


# The rule's variants by policy name: the defaults above (Autoware's margins), and the
# parameters scripts/tune_rule.py chose on the validation bank (written next to the shipped
# checkpoints).
RULE_POLICIES = ('rule_based', 'rule_tuned')
TUNED_RULE_FILE = Path(__file__).resolve().parent / 'checkpoints' / 'rule_tuned.json'


def rule_config(name: str) -> GapAcceptanceConfig:
    """Return the parameters of the rule policy ``name`` (one of :data:`RULE_POLICIES`).

    Raises:
        ValueError: an unknown name, or a tuned-rule file that is missing or malformed.
    """
    if name == 'rule_based':
        return GapAcceptanceConfig()
    if name != 'rule_tuned':
        raise ValueError(f'no rule policy {name!r}; rule policies: {", ".join(RULE_POLICIES)}')
    try:
        data = json.loads(TUNED_RULE_FILE.read_text())
        params = data['params']
        known = {f.name for f in fields(GapAcceptanceConfig)}
        bad = sorted(set(params) - known)
        if bad:
            raise ValueError(f'unknown parameters {bad}')
        return GapAcceptanceConfig(**{k: float(v) for k, v in params.items()})
    except (OSError, KeyError, TypeError, ValueError) as exc:
        raise ValueError(f'{TUNED_RULE_FILE.name} does not hold the tuned rule ({exc}); '
                         f'write it with scripts/tune_rule.py') from exc


def rule_params(config: GapAcceptanceConfig) -> dict[str, float]:
    """Return the parameters as a plain dict (for JSON)."""
    return {k: float(v) for k, v in asdict(config).items()}


@dataclass(frozen=True)
class Occupancy:
    """When a vehicle with a pending conflict is predicted to hold its conflict zone.

    Attributes:
        vehicle_id: the vehicle.
        zone: its conflict zone with the ego path.
        t_in, t_out: s from now until its front enters and its rear leaves the zone, at
            constant speed (``inf`` for a vehicle waiting short of its zone).
    """

    vehicle_id: int
    zone: ConflictZone
    t_in: float
    t_out: float


def occupancy(snap: TrafficSnapshot, min_speed: float) -> list[Occupancy]:
    """Return the predicted zone occupancy of every vehicle whose conflict is pending.

    Pending: neither the vehicle nor the ego has left their common zone. The prediction
    is constant speed (at least ``min_speed``); a vehicle slower than ``min_speed`` short
    of its zone is taken as waiting and never arrives. The rule and the safety gate both
    decide on it.
    """
    lay = get_layout(snap.layout)
    ego_rear = snap.ego.path_s - 0.5 * snap.ego.length
    out = []
    for o in snap.others:
        zone = lay.conflicts.get((o.lane, o.route))
        if zone is None:
            continue
        rear, front = o.path_s - 0.5 * o.length, o.path_s + 0.5 * o.length
        if rear >= zone.other_out or ego_rear >= zone.ego_out:
            continue                                       # one of the two has cleared
        v = max(o.speed, min_speed)
        t_in = max(zone.other_in - front, 0.0) / v
        t_out = (zone.other_out - rear) / v
        if o.speed < min_speed and front < zone.other_in:
            t_in, t_out = math.inf, math.inf               # stopped short of the zone
        out.append(Occupancy(o.id, zone, t_in, t_out))
    return out


def _time_to_cover(d: float, v: float, a: float, v_max: float) -> float:
    """Time to travel ``d`` from speed ``v`` accelerating at ``a`` up to ``v_max``."""
    if d <= 0.0:
        return 0.0
    v = max(v, 0.0)
    t_acc = max(v_max - v, 0.0) / a
    d_acc = v * t_acc + 0.5 * a * t_acc * t_acc
    if d <= d_acc:
        return (-v + math.sqrt(v * v + 2.0 * a * d)) / a
    return t_acc + (d - d_acc) / v_max


class GapAcceptancePolicy:
    """Stateful rule-based policy; ``reset`` at every new episode."""

    name = 'rule_based'

    def __init__(self, config: GapAcceptanceConfig | None = None) -> None:
        """Create the policy."""
        self.config = config or GapAcceptanceConfig()
        self._safe_time = 0.0
        self._committed = False

    def reset(self) -> None:
        """Forget the safety timer and the commitment."""
        self._safe_time = 0.0
        self._committed = False

    def _conflicting(self, snap: TrafficSnapshot) -> tuple[bool, float]:
        """Whether any vehicle's window overlaps the ego's, and the nearest stop point."""
        cfg = self.config
        ego = snap.ego
        ego_front = ego.path_s + 0.5 * ego.length
        ego_rear = ego.path_s - 0.5 * ego.length
        unsafe = False
        stop_at = math.inf
        first_zone_ahead = math.inf      # of the pending zones the ego has not entered
        for occ in occupancy(snap, cfg.min_speed):
            zone = occ.zone
            if ego_front < zone.ego_in:
                first_zone_ahead = min(first_zone_ahead, zone.ego_in)
            e_in = _time_to_cover(zone.ego_in - ego_front, ego.speed, cfg.go_accel,
                                  cfg.go_speed)
            e_out = _time_to_cover(zone.ego_out - ego_rear, ego.speed, cfg.go_accel,
                                   cfg.go_speed)
            if e_in < occ.t_out + cfg.margin_after and occ.t_in - cfg.margin_before < e_out:
                unsafe = True
                stop_at = min(stop_at, zone.ego_in - cfg.stop_margin)
        if unsafe:
            # Wait before the first zone still ahead, never inside an earlier zone whose
            # traffic would reach the waiting ego.
            stop_at = min(stop_at, first_zone_ahead - cfg.stop_margin)
        return unsafe, stop_at

    def act(self, snap: TrafficSnapshot) -> float:
        """Acceleration for this snapshot, m/s^2, in the action range."""
        cfg = self.config
        ego = snap.ego
        unsafe, stop_at = self._conflicting(snap)
        self._safe_time = 0.0 if unsafe else self._safe_time + cfg.dt
        ego_front = ego.path_s + 0.5 * ego.length
        if unsafe and not self._committed:
            gap = stop_at - ego_front
            if ego.speed > 1.0 and gap < ego.speed ** 2 / (2.0 * cfg.judge_decel):
                self._committed = True                      # past the pass-judge line
        if self._committed or self._safe_time >= cfg.safe_duration - 1e-9:
            target = cfg.go_speed
            accel = cfg.go_accel if ego.speed < target else cfg.gain * (target - ego.speed)
        elif math.isfinite(stop_at):
            gap = max(stop_at - ego_front, 0.0)
            target = min(cfg.approach_speed, math.sqrt(2.0 * 1.5 * gap))
            accel = cfg.gain * (target - ego.speed)
            if gap < 3.0 * max(ego.speed, 0.1):
                accel = min(accel, -ego.speed ** 2 / (2.0 * max(gap, 0.2)))
        else:
            accel = cfg.gain * (cfg.approach_speed - ego.speed)
        return min(max(accel, ACTION_MIN), ACTION_MAX)
