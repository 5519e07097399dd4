"""Conversion and validation between core snapshots and tmaml_msgs messages.

Imports message classes only (never rclpy), so it is tested without a ROS context.
"""

from __future__ import annotations

import math
from typing import Any

from intersection_sim.layout import NAMED_LAYOUTS
from intersection_sim.reward import ACTION_MAX, ACTION_MIN
from intersection_sim.state import Command, EpisodeResult, TrafficSnapshot, VehicleSnap

MAX_OTHERS = 64
_FLOAT_FIELDS = ('x', 'y', 'yaw', 'speed', 'acceleration', 'length', 'width', 'path_s')
# Plausible magnitudes of a vehicle's fields (unit, bound): a finite value beyond them is a
# corrupt message, not a vehicle (a speed of 1e154 m/s would overflow the rule's checks).
PLAUSIBLE = {'x': ('m', 1e4), 'y': ('m', 1e4), 'yaw': ('rad', 100.0), 'speed': ('m/s', 100.0),
             'acceleration': ('m/s^2', 100.0), 'length': ('m', 50.0), 'width': ('m', 10.0),
             'path_s': ('m', 1e4)}


class InvalidMessageError(ValueError):
    """A message that cannot be used; the text says which field and why."""


def vehicle_to_msg(v: VehicleSnap, msg_cls: Any) -> Any:
    """Fill a ``tmaml_msgs/VehicleState`` from a snapshot."""
    m = msg_cls()
    m.id = int(v.id)
    for name in _FLOAT_FIELDS:
        setattr(m, name, float(getattr(v, name)))
    m.route = int(v.route)
    m.lane = int(v.lane)
    m.yielding = bool(v.yielding)
    return m


def snapshot_to_msg(snap: TrafficSnapshot, msg_cls: Any, vehicle_cls: Any,
                    stamp: Any = None, frame_id: str = 'map') -> Any:
    """Build a ``tmaml_msgs/TrafficState`` (``stamp`` a builtin_interfaces/Time)."""
    m = msg_cls()
    if stamp is not None:
        m.header.stamp = stamp
    m.header.frame_id = frame_id
    m.step = int(snap.step)
    m.episode_id = int(snap.episode_id)
    m.layout = snap.layout
    m.sim_time = float(snap.sim_time)
    m.ego = vehicle_to_msg(snap.ego, vehicle_cls)
    m.others = [vehicle_to_msg(o, vehicle_cls) for o in snap.others]
    return m


def _vehicle_from_msg(m: Any, where: str) -> VehicleSnap:
    values = {}
    for name in _FLOAT_FIELDS:
        x = float(getattr(m, name))
        if not math.isfinite(x):
            raise InvalidMessageError(f'{where}.{name} is {x} (must be finite)')
        unit, bound = PLAUSIBLE[name]
        if abs(x) > bound:
            raise InvalidMessageError(f'{where}.{name} is {x} {unit}: outside the plausible '
                                      f'range [-{bound:g}, {bound:g}] {unit}')
        values[name] = x
    for name in ('length', 'width'):
        if values[name] <= 0.0:
            raise InvalidMessageError(f'{where}.{name} is {values[name]} m: a non-positive '
                                      f'size (must be > 0)')
    if values['speed'] < 0.0:
        raise InvalidMessageError(f'{where}.speed is negative ({values["speed"]} m/s)')
    if int(m.route) > 2:
        raise InvalidMessageError(f'{where}.route is {m.route} (0 left, 1 straight, 2 right)')
    return VehicleSnap(id=int(m.id), route=int(m.route), lane=int(m.lane),
                       yielding=bool(m.yielding), **values)


def snapshot_from_msg(m: Any) -> TrafficSnapshot:
    """Validate and convert a ``tmaml_msgs/TrafficState``.

    Raises:
        InvalidMessageError: a non-finite or impossible value, an unknown layout, too many
            vehicles or duplicate vehicle ids.
    """
    if m.layout not in NAMED_LAYOUTS:
        raise InvalidMessageError(f'unknown layout {m.layout!r}; known: {sorted(NAMED_LAYOUTS)}')
    if not math.isfinite(float(m.sim_time)):
        raise InvalidMessageError(f'sim_time is {m.sim_time} (must be finite)')
    if len(m.others) > MAX_OTHERS:
        raise InvalidMessageError(f'{len(m.others)} vehicles (at most {MAX_OTHERS})')
    ego = _vehicle_from_msg(m.ego, 'ego')
    others = tuple(_vehicle_from_msg(o, f'others[{i}]') for i, o in enumerate(m.others))
    ids = [ego.id] + [o.id for o in others]
    if len(set(ids)) != len(ids):
        i = next(i for i, o in enumerate(others) if o.id in ids[:i + 1])
        raise InvalidMessageError(f'others[{i}].id {others[i].id} is a duplicate vehicle id '
                                  f'(ids {ids})')
    return TrafficSnapshot(step=int(m.step), episode_id=int(m.episode_id), layout=m.layout,
                           sim_time=float(m.sim_time), ego=ego, others=others)


_EVENT_INTS = ('episode_id', 'seed', 'outcome', 'num_vehicles', 'steps', 'fallback_steps',
               'rejected_commands', 'duplicate_commands', 'late_commands',
               'mismatched_commands', 'vetoes')
_EVENT_FLOATS = ('duration', 'episode_return', 'min_ttc', 'max_abs_jerk')


def result_to_msg(res: EpisodeResult, msg_cls: Any, stamp: Any = None,
                  frame_id: str = 'map') -> Any:
    """Build a ``tmaml_msgs/EpisodeEvent`` from an episode result (``stamp`` a Time)."""
    m = msg_cls()
    if stamp is not None:
        m.header.stamp = stamp
    m.header.frame_id = frame_id
    for name in _EVENT_INTS:
        setattr(m, name, int(getattr(res, name) or 0))
    for name in _EVENT_FLOATS:
        setattr(m, name, float(getattr(res, name)))
    m.layout = res.layout
    m.policy = res.policy
    return m


def result_from_msg(m: Any) -> EpisodeResult:
    """Convert a ``tmaml_msgs/EpisodeEvent`` (rosbags or rclpy) to an episode result.

    The outcome stays the message's plain int (a foreign bag may carry a code that is not an
    :class:`~intersection_sim.state.Outcome`; its ``outcome_name`` then reads
    ``unknown (<code>)``).
    """
    # Counters added to the message later are absent from one decoded with an earlier
    # release's definition (a bag recorded before them): they read 0.
    values: dict[str, Any] = {name: int(getattr(m, name, 0)) for name in _EVENT_INTS}
    values.update({name: float(getattr(m, name)) for name in _EVENT_FLOATS})
    return EpisodeResult(layout=str(m.layout), policy=str(m.policy), **values)


def command_to_msg(cmd: Command, msg_cls: Any, header: Any = None) -> Any:
    """Build a ``tmaml_msgs/AccelCommand`` from a :class:`Command`.

    ``header`` is the answered state's header, echoed.
    """
    m = msg_cls()
    if header is not None:
        m.header = header
    m.episode_id = int(cmd.episode_id)
    m.step = int(cmd.step)
    m.acceleration = float(cmd.acceleration)
    m.source = int(cmd.source)
    m.policy = str(cmd.policy)
    m.reason = str(cmd.reason)
    return m


def command_from_msg(m: Any) -> Command:
    """Read a ``tmaml_msgs/AccelCommand`` (values are checked by whoever applies it).

    ``stamp`` is the echoed header stamp.
    """
    return Command(episode_id=int(m.episode_id), step=int(m.step),
                   acceleration=float(m.acceleration), source=int(m.source),
                   policy=str(m.policy), reason=str(m.reason),
                   stamp=(int(m.header.stamp.sec), int(m.header.stamp.nanosec)))


def check_acceleration(value: float) -> str:
    """Why a commanded acceleration is refused, or ``''`` when it is usable."""
    if not math.isfinite(value):
        return f'non-finite acceleration {value}'
    if not ACTION_MIN - 1e-6 <= value <= ACTION_MAX + 1e-6:
        return f'acceleration {value:.6g} m/s^2 outside [{ACTION_MIN}, {ACTION_MAX}]'
    return ''
