"""``ros2 run tmaml_planner bag_eval``: evaluate policies on recorded bags (DESIGN.md 6).

``closed-loop``: the recorded traffic replayed non-reactively, the ego driven by each
``--policy`` in-process (:mod:`tmaml_planner.recorded.replay`); a row for the log itself first.
``open-loop``: the recorded states published to a real ``planner_node`` process per policy,
its commands compared with the recorded ones (:mod:`tmaml_planner.nodes.open_loop_client`).

Both print a metrics table; ``--json PATH`` writes the figures (and prints PATH last),
``--plot PATH`` writes a figure. Bad input (a missing, empty, foreign or unreadable bag, no
complete episode, an unusable checkpoint) ends with one ``bag_eval: error: ...`` line naming
the problem and the fix, and exit code 2; a truncated bag is evaluated as far as it goes,
with a warning.
"""

from __future__ import annotations

import json
import sys
import tempfile
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any, ClassVar, Literal, Union

import tyro

from intersection_sim.bags import BagError
from intersection_sim.state import Outcome
from tmaml_planner.checkpoint import CheckpointError
from tmaml_planner.policies import DEFAULT_POLICY, Policy, make_policy
from tmaml_planner.recorded.replay import (
    ClosedLoopResult,
    ReplayData,
    ReplayError,
    closed_loop,
    format_closed_loop_table,
    format_open_loop_table,
    load_replay,
    logged_results,
    open_loop_plan,
    summarize_closed_loop,
    summarize_open_loop,
)
from tmaml_planner.recorded.transitions import RecordingError
from tmaml_planner.safety_gate import GateConfig, SafetyGate, check_margin, deployed_gate

PROG = 'bag_eval'
EXIT_BAD_INPUT = 2
_BAG_HINT = ('bag_eval reads rosbag2 MCAP bags of /traffic_state and /accel_cmd: record '
             'them with `ros2 run intersection_sim sim_node --ros-args -p bag_path:=DIR` or '
             '`ros2 bag record -s mcap /traffic_state /accel_cmd /episode_event`')


class BadInputError(Exception):
    """Input the command cannot use; the text names the problem and the fix."""


@dataclass(frozen=True)
class _Common:
    """Options of both commands.

    Attributes:
        bags: bag directories (or .mcap files), one or more.
        policy: 'rule_based', a shipped checkpoint name or a .pt path; repeat for several
            (none given: t_maml_ddpg_gated, the default policy).
        json: write the figures as JSON to this path (printed last).
        plot: write a figure (PNG) to this path.
        torch_threads: torch intra-op threads.
    """

    bags: Annotated[tuple[Path, ...], tyro.conf.Positional,
                    tyro.conf.arg(metavar='BAG', help_behavior_hint='(required)')]
    policy: tyro.conf.UseAppendAction[tuple[str, ...]] = ()
    json: Path | None = None
    plot: Path | None = None
    torch_threads: int = 1


@dataclass(frozen=True)
class ClosedLoopCommand(_Common):
    """Replay the logged vehicles as recorded; each policy drives the ego from its logged start.

    The ego moves with the simulator kinematics; the traffic does not react to it.

    Attributes:
        safety_gate: drive through the safety gate, as planner_node does by default.
        gate_margin_before: s, the gate's margin before a vehicle enters a zone (as
            planner_node's ``gate_margin_before_s``).
        gate_margin_after: s, its margin after the vehicle has left (``gate_margin_after_s``).
        gate_as_trained: a policy trained behind the gate drives behind the margins it was
            trained with, the two margins above holding for the others (as planner_node's
            ``gate_as_trained``); --no-gate-as-trained: every policy behind the margins above.
    """

    name: ClassVar[str] = 'closed-loop'
    safety_gate: bool = True
    gate_margin_before: float = GateConfig().margin_before
    gate_margin_after: float = GateConfig().margin_after
    gate_as_trained: bool = True

    def gate(self, policy: Policy | None = None) -> SafetyGate | None:
        """Return the gate ``policy`` drives through (None with ``--no-safety-gate``).

        Without a policy: the options' margins, checked.
        """
        for flag, value in (('--gate-margin-before', self.gate_margin_before),
                            ('--gate-margin-after', self.gate_margin_after)):
            try:
                check_margin(flag, value)
            except ValueError as exc:
                raise BadInputError(f"{exc} (as planner_node's gate margins)") from None
        if not self.safety_gate:
            return None
        configured = GateConfig(margin_before=self.gate_margin_before,
                                margin_after=self.gate_margin_after)
        trained = None if policy is None else getattr(policy, 'trained_gate', None)
        return SafetyGate(deployed_gate(configured, trained, self.gate_as_trained))


@dataclass(frozen=True)
class OpenLoopCommand(_Common):
    """Publish the recorded states to planner_node and compare its commands with the recorded.

    Attributes:
        pace: publish at the recorded rate, or as fast as the planner answers.
        answer_timeout: s to wait for an answer.
        log_dir: keep the planner logs here (None: a temporary folder).
    """

    name: ClassVar[str] = 'open-loop'
    pace: Literal['recorded', 'answer'] = 'recorded'
    answer_timeout: float = 2.0
    log_dir: Path | None = None


Command = Union[  # noqa: UP007 (tyro reads the Annotated subcommand names from a Union)
    Annotated[ClosedLoopCommand,
              tyro.conf.subcommand('closed-loop',
                                   description='non-reactive closed loop on the logged traffic')],
    Annotated[OpenLoopCommand,
              tyro.conf.subcommand('open-loop',
                                   description='recorded states through a planner_node process')],
]


def parse_args(argv: Sequence[str] | None = None) -> ClosedLoopCommand | OpenLoopCommand:
    """Parse the command line (``--help`` and usage errors exit, as argparse does)."""
    return tyro.cli(Command, prog=PROG, description=__doc__,  # type: ignore[call-overload]
                    args=argv)


def _load(paths: Sequence[Path]) -> ReplayData:
    try:
        data = load_replay(paths)
    except BagError as exc:
        hint = f'. {_BAG_HINT}' if 'empty bag' in str(exc) else ''
        raise BadInputError(f'{exc}{hint}') from None
    except (ReplayError, RecordingError) as exc:
        raise BadInputError(str(exc)) from None
    for w in data.warnings:
        print(f'{PROG}: warning: {w}', file=sys.stderr)
    if data.truncated:
        print(f'{PROG}: warning: evaluating the {len(data.episodes)} complete episode(s) '
              f'recovered ({data.summary()})', file=sys.stderr)
    return data


def _policies(specs: Sequence[str], threads: int) -> list[Policy]:
    out = []
    for spec in specs:
        try:
            out.append(make_policy(spec, threads=threads))
        except CheckpointError as exc:
            raise BadInputError(f'policy {spec!r}: {exc}') from None
    return out


class RunFailedError(Exception):
    """A run that could not be completed (a planner process that failed)."""


def _label(spec: str) -> str:
    """Name a policy in tables: a checkpoint file by its stem."""
    return Path(spec).stem if spec.endswith('.pt') else spec


def _closed_loop(args: ClosedLoopCommand, data: ReplayData,
                 specs: Sequence[str]) -> dict[str, Any]:
    policies = _policies(specs, args.torch_threads)
    logged = logged_results(data)
    names = sorted({r.policy for r in logged if r.policy})
    rows = [summarize_closed_loop(logged, f'log ({",".join(names) or "recorded"})')]
    episodes: dict[str, list[dict[str, Any]]] = {'log': [r.as_dict() for r in logged]}
    runs: dict[str, list[ClosedLoopResult]] = {}
    gates: dict[str, dict[str, float] | None] = {}
    for spec, policy in zip(specs, policies, strict=True):
        gate = args.gate(policy)
        results = closed_loop(data, policy, gate=gate)
        label = _label(spec)
        gates[label] = None if gate is None else {
            'margin_before_s': gate.config.margin_before,
            'margin_after_s': gate.config.margin_after}
        rows.append(summarize_closed_loop(results, label))
        episodes[label] = [r.as_dict() for r in results]
        runs[label] = results
    print(format_closed_loop_table(rows))
    reacted = rows[-1].get('traffic_reacted_episodes', 0)
    print(f'{len(data.episodes)} episode(s) from {len(data.bags)} bag(s); non-reactive '
          f'traffic: in {reacted} episode(s) a logged vehicle yielded to or followed the '
          f'logged ego')
    if args.plot is not None:
        _plot_closed_loop(args.plot, data, runs)
    return {'rows': rows, 'gates': gates, 'episodes': episodes}


def _open_loop(args: OpenLoopCommand, data: ReplayData,
               specs: Sequence[str]) -> dict[str, Any]:
    _policies(specs, args.torch_threads)          # a bad checkpoint fails here, clearly
    from tmaml_planner.cli.launcher import LaunchError
    from tmaml_planner.nodes.open_loop_client import run_open_loop

    plan = open_loop_plan(data)
    rows, answers_by = [], {}
    with tempfile.TemporaryDirectory(prefix='bag_eval-') as tmp:
        for j, spec in enumerate(specs):
            log_dir = (args.log_dir or Path(tmp)) / f'planner-{j}'
            try:
                answers = run_open_loop(plan, spec, pace=args.pace,
                                        answer_timeout=args.answer_timeout, log_dir=log_dir,
                                        planner_params={'torch_threads': args.torch_threads})
            except LaunchError as exc:
                raise RunFailedError(f'open loop with policy {spec!r} failed: {exc}') from None
            rows.append(summarize_open_loop(plan, answers, _label(spec)))
            answers_by[_label(spec)] = answers
    print(format_open_loop_table(rows))
    print(f'{len(plan)} recorded states of {len(data.episodes)} episode(s) published at '
          f'pace {args.pace!r}; errors against the {rows[0]["compared"]} recorded commands')
    if args.plot is not None:
        _plot_open_loop(args.plot, plan, answers_by)
    return {'rows': rows, 'pace': args.pace}


def _plot_closed_loop(path: Path, data: ReplayData,
                      runs: dict[str, list[ClosedLoopResult]]) -> None:
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    dt = 0.1
    for ep in data.episodes:
        axes[0].plot([s.step * dt for s in ep.states], [s.ego.speed for s in ep.states],
                     color='0.6', lw=0.8)
    colours = plt.rcParams['axes.prop_cycle'].by_key()['color']
    for j, (label, results) in enumerate(runs.items()):
        for k, r in enumerate(results):
            axes[0].plot([i * dt for i in range(len(r.ego_v))], r.ego_v, lw=0.9,
                         color=colours[j % len(colours)], label=label if k == 0 else None)
    axes[0].plot([], [], color='0.6', label='log')
    axes[0].set(xlabel='time (s)', ylabel='ego speed (m/s)', title='ego speed per episode')
    axes[0].legend(fontsize=8)
    names = [o.label for o in (Outcome.PASSED, Outcome.COLLISION, Outcome.TIMEOUT,
                                Outcome.LOG_ENDED)]
    width = 0.8 / max(len(runs), 1)
    for j, (label, results) in enumerate(runs.items()):
        n = max(len(results), 1)
        counts = [sum(r.as_dict()['outcome_name'] == o for r in results) / n for o in names]
        axes[1].bar([i + j * width for i in range(len(names))], counts, width, label=label)
    axes[1].set_xticks([i + 0.4 - width / 2 for i in range(len(names))], names)
    axes[1].set(ylabel='share of episodes', title='outcomes (non-reactive replay)')
    axes[1].legend(fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _plot_open_loop(path: Path, plan: Sequence[Any], answers_by: dict[str, list[Any]]) -> None:
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    x = list(range(len(plan)))
    axes[0].plot(x, [r.recorded if r.recorded is not None else float('nan') for r in plan],
                 color='0.3', lw=1.5, label='recorded')
    for label, answers in answers_by.items():
        axes[0].plot(x, [a.acceleration if a is not None else float('nan') for a in answers],
                     lw=0.9, label=label)
        lat = [1e3 * a.latency_s for a in answers if a is not None]
        if lat:
            axes[1].hist(lat, bins=40, histtype='step', label=label)
    axes[0].set(xlabel='recorded state (all episodes)', ylabel='command (m/s^2)',
                title='planner commands vs recorded')
    axes[1].set(xlabel='answer time (ms)', ylabel='states', title='latency', yscale='log')
    for ax in axes:
        ax.legend(fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _one_line(exc: BaseException) -> str:
    """Put the exception's text on one line (torch's load errors span several)."""
    return ' '.join(str(exc).split())


def run(argv: Sequence[str] | None = None) -> int:
    """Parse ``argv``, run the command, print the results; return the exit code."""
    args = parse_args(argv)
    specs = list(args.policy) or [DEFAULT_POLICY]
    t0 = time.monotonic()
    try:
        if not args.bags:
            raise BadInputError('no bag given: name one or more bag directories (or .mcap '
                                'files) after the command')
        if args.torch_threads < 1:
            raise BadInputError(f'--torch-threads must be >= 1, got {args.torch_threads}')
        if isinstance(args, OpenLoopCommand) and not args.answer_timeout > 0:
            raise BadInputError(f'--answer-timeout must be > 0 s, got {args.answer_timeout}')
        if isinstance(args, ClosedLoopCommand):
            args.gate()               # its values are checked before the bags are read
        data = _load(args.bags)
        if isinstance(args, ClosedLoopCommand):
            report = _closed_loop(args, data, specs)
        else:
            report = _open_loop(args, data, specs)
        report = {'command': args.name, 'bags': data.bags, 'truncated': data.truncated,
                  'skipped': data.skipped, 'warnings': [str(w) for w in data.warnings],
                  'wall_time_s': round(time.monotonic() - t0, 2), **report}
        if args.plot is not None:
            print(f'plot: {args.plot}')
        if args.json is not None:
            args.json.parent.mkdir(parents=True, exist_ok=True)
            args.json.write_text(json.dumps(report, indent=2) + '\n')
            print(args.json)
    except OSError as exc:
        print(f'{PROG}: error: {_one_line(exc)} (check the path and its permissions)',
              file=sys.stderr)
        return EXIT_BAD_INPUT
    except BadInputError as exc:
        print(f'{PROG}: error: {_one_line(exc)}', file=sys.stderr)
        return EXIT_BAD_INPUT
    except RunFailedError as exc:
        print(f'{PROG}: error: {exc}', file=sys.stderr)
        return 1
    return 0


def main(argv: Sequence[str] | None = None) -> None:
    """Entry point of ``ros2 run tmaml_planner bag_eval`` (exit code 2 on bad input)."""
    try:
        code = run(argv)
    except KeyboardInterrupt:
        code = 130
    raise SystemExit(code)


if __name__ == '__main__':
    main()
