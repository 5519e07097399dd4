"""ROS 2 node: traffic_state in, accel_cmd out, through :class:`PlannerCore`."""

from __future__ import annotations

from dataclasses import replace

from rcl_interfaces.msg import ParameterDescriptor, SetParametersResult
from rclpy.node import Node
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.serialization import deserialize_message
from std_srvs.srv import Trigger

from intersection_sim.conversions import command_to_msg
from intersection_sim.nodes.ros_params import declare_number, number_problem
from intersection_sim.nodes.spin import run_node
from intersection_sim.state import Command
from tmaml_msgs.msg import AccelCommand, TrafficState
from tmaml_planner.checkpoint import CheckpointError
from tmaml_planner.planner_core import PlannerCore
from tmaml_planner.policies import DEFAULT_POLICY, LoadedPolicy, load_policy, reload_policy
from tmaml_planner.safety_gate import MARGIN_RANGE, GateConfig, SafetyGate, deployed_gate

AGE_RANGE = (0.01, 60.0)     # s, max_state_age_s
LEAD_RANGE = (0.0, 3600.0)   # s, max_state_lead_s
NUMBER_RANGES = {'max_state_age_s': AGE_RANGE, 'max_state_lead_s': LEAD_RANGE,
                 'gate_margin_before_s': MARGIN_RANGE, 'gate_margin_after_s': MARGIN_RANGE}
RELIABLE = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE,
                      history=HistoryPolicy.KEEP_LAST)


class PlannerNode(Node):
    """Thin adapter: decode, call the core, encode, publish.

    The policy changes between two states, with no gap in the commands, when the ``policy``
    parameter is set or when ``~/reload`` (std_srvs/Trigger) finds that the current policy's
    checkpoint file changed (a trainer wrote a new one to the same path).

    The gate's margins: with ``gate_as_trained`` (the default) a policy whose checkpoint was
    trained behind the gate runs behind the margins it was trained with, on start and after
    every switch or reload; ``gate_margin_before_s`` / ``gate_margin_after_s`` hold for the
    policies trained without the gate (the rules, the paper's checkpoints), and for every
    policy once ``gate_as_trained`` is false.
    """

    def __init__(self) -> None:
        """Declare parameters, load the policy, wire the topics and the reload service."""
        super().__init__('planner_node')
        p = self.declare_parameter
        spec = p('policy', DEFAULT_POLICY, ParameterDescriptor(
            description="'rule_based', a shipped checkpoint name, or a .pt path")).value
        age = declare_number(self, 'max_state_age_s', 0.5, 'a state older than this (stamp '
                             'vs clock) gets a fallback, s', *AGE_RANGE)
        lead = declare_number(self, 'max_state_lead_s', 0.5, 'a state stamped further ahead '
                              'of the clock than this gets a fallback (a clock that jumped), s',
                              *LEAD_RANGE)
        self.threads = p('torch_threads', 1, ParameterDescriptor(
            description='torch intra-op threads (1 avoids contention on small machines)')).value
        self.gate_on = p('safety_gate', True, ParameterDescriptor(
            description='run every policy command through the safety gate')).value
        self.gate_as_trained = p('gate_as_trained', True, ParameterDescriptor(
            description='a policy trained behind the safety gate runs behind the margins it '
                        'was trained with; gate_margin_*_s hold for the other policies (all '
                        'of them when false)')).value
        default = GateConfig()
        self.gate_config = GateConfig(
            margin_before=declare_number(
                self, 'gate_margin_before_s', default.margin_before,
                "the gate's margin: clear of a conflict zone this long before a vehicle "
                'enters it, s', *MARGIN_RANGE),
            margin_after=declare_number(
                self, 'gate_margin_after_s', default.margin_after,
                "the gate's margin: enter a conflict zone no sooner than this after a "
                'vehicle has left it, s', *MARGIN_RANGE))
        self.loaded = load_policy(spec, threads=self.threads)
        self.core = PlannerCore(self.loaded.policy, max_state_age=age, max_state_lead=lead)
        self._apply_gate()
        self.add_on_set_parameters_callback(self._on_set_parameters)
        self.create_service(Trigger, '~/reload', self._on_reload)
        self.pub = self.create_publisher(AccelCommand, 'accel_cmd', RELIABLE)
        self.create_subscription(TrafficState, 'traffic_state', self._on_state, RELIABLE,
                                 raw=True)
        self.get_logger().info(f'policy {self.core.policy.name!r} (k={self.core.policy.k}), '
                               f'max state age {age:.2f} s, lead {lead:.2f} s, safety gate '
                               f'{self._gate_text()}')
        self._warn_if_not_as_trained()

    def _warn_if_not_as_trained(self) -> None:
        """Log a warning when the policy runs without the gate it was trained behind."""
        warning = self.core.deployment_warning()
        if warning:
            self.get_logger().warning(warning)

    def _apply_gate(self) -> bool:
        """Put the gate the parameters and the policy call for around the policy.

        Returns:
            whether the gate changed (on, off, or its margins).
        """
        old = self.core.gate
        if not self.gate_on:
            self.core.gate = None
            return old is not None
        cfg = deployed_gate(self.gate_config, getattr(self.core.policy, 'trained_gate', None),
                            self.gate_as_trained)
        if old is not None and old.config == cfg:
            return False
        self.core.gate = SafetyGate(cfg)
        return True

    def _gate_text(self) -> str:
        gate = self.core.gate
        if gate is None:
            return 'off'
        g = gate.config
        trained = getattr(self.core.policy, 'trained_gate', None) is not None
        why = 'as trained' if trained and self.gate_as_trained else 'gate_margin_*_s'
        return f'on (margins {g.margin_before:g} s / {g.margin_after:g} s, {why})'

    def _on_set_parameters(self, params: list) -> SetParametersResult:
        """Check every parameter of the set first, then apply them all (or none)."""
        loaded = None
        for prm in params:
            if prm.name == 'policy':
                try:
                    loaded = load_policy(str(prm.value), threads=self.threads)
                except CheckpointError as exc:
                    return SetParametersResult(successful=False, reason=str(exc))
            elif prm.name in NUMBER_RANGES:
                problem = number_problem(prm.name, prm.value, *NUMBER_RANGES[prm.name])
                if problem:
                    return SetParametersResult(successful=False, reason=problem)
            elif (prm.name in ('safety_gate', 'gate_as_trained')
                  and not isinstance(prm.value, bool)):
                return SetParametersResult(successful=False,
                                           reason=f'{prm.name} must be true or false')
        for prm in params:
            if prm.name == 'policy' and loaded is not None:
                self._use(loaded)
            elif prm.name == 'max_state_age_s':
                self.core.max_state_age = float(prm.value)
            elif prm.name == 'max_state_lead_s':
                self.core.max_state_lead = float(prm.value)
            elif prm.name in ('gate_margin_before_s', 'gate_margin_after_s'):
                field = prm.name.removeprefix('gate_').removesuffix('_s')
                self.gate_config = replace(self.gate_config, **{field: float(prm.value)})
            elif prm.name == 'safety_gate':
                self.gate_on = prm.value
            elif prm.name == 'gate_as_trained':
                self.gate_as_trained = prm.value
        margins = {prm.name for prm in params} & {'gate_margin_before_s', 'gate_margin_after_s'}
        self._after_change(loaded is not None, bool(margins))
        return SetParametersResult(successful=True)

    def _after_change(self, switched: bool, margins_set: bool = False) -> None:
        """Follow a parameter change or a reload: the gate it calls for, logged, and checked.

        A margin set while the policy runs behind its training margins changes nothing
        now; the log says so.
        """
        changed = self._apply_gate()
        if changed:
            self.get_logger().info(f'safety gate {self._gate_text()}')
        elif (margins_set and self.core.gate is not None and self.gate_as_trained
              and getattr(self.core.policy, 'trained_gate', None) is not None):
            self.get_logger().info(f'gate_margin_*_s set to {self.gate_config.margin_before:g} '
                                   f's / {self.gate_config.margin_after:g} s; the safety gate '
                                   f'stays {self._gate_text()} (gate_as_trained)')
        if changed or switched:
            self._warn_if_not_as_trained()

    def _use(self, loaded: LoadedPolicy) -> None:
        old = self.core.policy.name
        self.loaded = loaded
        self.core.set_policy(loaded.policy)
        self.get_logger().info(f'switched from policy {old!r} to {loaded.policy.name!r} '
                               f'(k={loaded.policy.k}, {loaded.path or loaded.spec})')

    def _on_reload(self, request: Trigger.Request,
                   response: Trigger.Response) -> Trigger.Response:
        name = self.core.policy.name
        try:
            loaded = reload_policy(self.loaded, threads=self.threads)
        except CheckpointError as exc:
            response.success = False
            response.message = f'kept policy {name!r}: {exc}'
            self.get_logger().error(f'reload failed, {response.message}')
            return response
        response.success = True
        if loaded is None:
            response.message = (f'policy {name!r} unchanged '
                                f'({self.loaded.path or "rule_based has no file"})')
        else:
            self._use(loaded)
            response.message = (f'reloaded {loaded.path}: policy {name!r} -> '
                                f'{loaded.policy.name!r}')
            self._after_change(True)
        self.get_logger().info(response.message)
        return response

    def _publish(self, cmd: Command, header: object | None) -> None:
        self.pub.publish(command_to_msg(cmd, AccelCommand, header))
        if cmd.reason.startswith('gate:'):
            self.get_logger().info(f'vetoed for episode {cmd.episode_id} step {cmd.step}: '
                                   f'{cmd.reason}', throttle_duration_sec=1.0)
        elif cmd.reason:
            self.get_logger().warning(f'fallback for episode {cmd.episode_id} step '
                                      f'{cmd.step}: {cmd.reason}', throttle_duration_sec=1.0)

    def _on_state(self, raw: bytes) -> None:
        try:
            msg = deserialize_message(raw, TrafficState)
        except Exception as exc:  # noqa: BLE001 - any decoding failure is a malformed input
            self._publish(self.core.on_malformed(len(raw), exc), None)
            return
        cmd = self.core.on_message(msg, self.get_clock().now().nanoseconds)
        if cmd is None:
            self.get_logger().warning(f'dropped out-of-order state: episode {msg.episode_id} '
                                      f'step {msg.step}', throttle_duration_sec=1.0)
            return
        self._publish(cmd, msg.header)


def main(args: list[str] | None = None) -> None:
    """Entry point of ``ros2 run tmaml_planner planner_node``."""
    run_node(PlannerNode, args, name='planner_node', package='tmaml_planner',
             params_file='planner.yaml',
             startup_errors=(CheckpointError, ValueError))


if __name__ == '__main__':
    main()
