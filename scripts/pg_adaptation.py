"""A policy-gradient step on the support returns, behind the gate at layout C (issue 11).

    scripts/in_env.sh python scripts/pg_adaptation.py        # needs no training

Issue 11's item 2 names two inner loops: a critic fitted on the K support episodes with
the actor stepped on it (what the project's adaptation does, measured behind the gate by
``scripts/gated_adaptation.py``), or a policy-gradient step on their returns. This study
measures the second on the same footing: the same archived gate-trained runs
(:data:`gated_adaptation.LABELS`), the same first ``--tasks`` layout-C tasks with the same
layout-A control tasks, the same K support episodes driven by each run's actor, training
noise and gate, and the same ``--eval`` fresh evaluation episodes behind the gate.

**The step.** The support episodes are driven by ``a*_t = mu(s_t) + x_t``, where ``x`` is the
run's exploration noise: an Ornstein-Uhlenbeck process ``x_t = c x_{t-1} + sqrt(1 - c^2)
std e_t`` (white for ``c = 0``), clipped to the action range and gated afterwards. Clipping
and the gate are part of the environment, so the behaviour policy is the history-dependent
Gaussian ``a*_t ~ N(mu(s_t) + c x_{t-1}, (1 - c^2) std^2)`` (``N(mu(s_0), std^2)`` at the
first step), with ``x_{t-1} = a*_{t-1} - mu(s_{t-1})``. Its log-density
(:func:`log_density`) is exact given the noise, which the study records
(:class:`RecordedNoise`): the clipped action alone would not give it back. REINFORCE with
returns to go (:func:`~tmaml_planner.learning.task_adaptation.task_data`, the run's reward
scale) and the run's critic as baseline, ``A_t = G_t - Q(s_t, mu(s_t))``, centred and
scaled to unit std over the support steps, gives the direction
``g = grad mean_t A_t log pi_t`` (:func:`pg_direction`). The actor moves along it by a
step whose size is set in action units: the root-mean-square change of ``mu`` over the
support states is :data:`DELTAS` (m/s^2; :func:`step_along`). There is no learning rate to
tune: the sizes are in the actions' units (the range is -6 to 3 m/s^2, the product actors
are capped at 2.98).

**What it cannot be in the product.** planner_node drives without exploration noise, so
bags recorded behind it hold no ``x``: a policy-gradient step has no score to work with
there. This is a study of the deployment step in the simulator, where the support is
driven with the training noise, as ``gated_adaptation.py`` does.

The table is ``gated_adaptation.py``'s (time saved by adapting on C, by the layout-A
control, C beyond the control; 95 % t-intervals over seeds), one row per model and step
size, plus the mean change of ``mu`` over the support states (``mean_shift``: positive
means the step makes the actor accelerate more). Results are cached per run
(``pg_adaptation.json``) and written to ``docs/results/pg_adaptation/``.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
import tyro

sys.path.insert(0, str(Path(__file__).resolve().parent))
import experiments  # noqa: E402  (the runner's presets, archive, Ray and intervals)
import gated_adaptation as ga  # noqa: E402  (the runs, the layout-C protocol, the table)

from tmaml_planner.evaluation import code_of  # noqa: E402
from tmaml_planner.learning.agents import Exploration  # noqa: E402

DELTAS = (0.1, 0.4)
"""m/s^2, root-mean-square change of the actor's actions over the support states."""


def variant(source: str, delta: float) -> str:
    """Name of an adapted actor: ``C, pg 0.1`` (layout-C episodes) or ``control, pg 0.1``."""
    return f'{source}, pg {delta}'


class RecordedNoise(Exploration):
    """:class:`Exploration` that also keeps each episode's noise, step by step.

    It draws exactly what the exploration it copies draws. ``history[key]`` is the list of
    noise values added to episode ``key``'s actions, before clipping.
    """

    def __init__(self, base: Exploration) -> None:
        """Take ``base``'s std and correlation; record from the first draw on."""
        super().__init__(base.std, 0.0, 1.0)
        self.c = base.c
        self.history: dict[int, list[float]] = {}

    def noise(self, episodes: Sequence[int] | np.ndarray,
              rng: np.random.Generator) -> np.ndarray:
        """Return the next noise value of each of ``episodes`` and record it."""
        out = super().noise(episodes, rng)
        for j, key in enumerate(episodes):
            self.history.setdefault(int(key), []).append(float(out[j]))
        return out


def log_density(x: torch.Tensor, first: torch.Tensor, c: float, std: float) -> torch.Tensor:
    """Per step, the log-density of the noise ``x`` under the OU process, up to a constant.

    ``x``: the steps of several episodes in order; ``first``: True at each episode's first
    step. ``-x_0^2 / (2 std^2)`` at a first step, ``-(x_t - c x_{t-1})^2 / (2 (1 - c^2)
    std^2)`` after it. Summed over an episode this is the log-density of its noise vector,
    a Gaussian with covariance ``std^2 c^|i - j|``, up to a constant.
    """
    prev = torch.cat([x.new_zeros(1), x[:-1]]) * (~first)
    inner = (1.0 - c * c) * std * std
    return torch.where(first, -x ** 2 / (2.0 * std * std), -(x - c * prev) ** 2 / (2.0 * inner))


def pg_direction(agent: Any, params: dict[str, torch.Tensor], states: torch.Tensor,
                 proposals: torch.Tensor, first: torch.Tensor, advantage: torch.Tensor,
                 c: float, std: float) -> list[torch.Tensor]:
    """Return the gradient of ``mean_t A_t log pi_t`` at ``params`` (an ascent direction).

    ``proposals``: the actions before clipping, ``mu_old(s_t) + x_t``; the noise at
    ``params`` is ``proposals - mu(s_t)``.
    """
    from torch.func import functional_call
    mu = functional_call(agent.actor, params, (states,))[:, 0]
    objective = torch.mean(advantage * log_density(proposals - mu, first, c, std))
    return list(torch.autograd.grad(objective, list(params.values())))


def step_along(agent: Any, params: dict[str, torch.Tensor], direction: Sequence[torch.Tensor],
               states: torch.Tensor, delta: float, corrections: int = 4
               ) -> dict[str, torch.Tensor]:
    """Return ``params + eta * direction``, ``eta`` set for an RMS action change of ``delta``.

    The change is measured over ``states``. ``eta`` starts from a small probe, assuming the
    change is linear in ``eta``, and is corrected ``corrections`` times by the ratio of the
    wanted to the measured change (the change is nearly linear at these sizes).
    """
    from torch.func import functional_call
    with torch.no_grad():
        base = functional_call(agent.actor, params, (states,))[:, 0]

        def moved(eta: float) -> tuple[dict[str, torch.Tensor], float]:
            new = {k: (p + eta * d).detach()
                   for (k, p), d in zip(params.items(), direction, strict=True)}
            mu = functional_call(agent.actor, new, (states,))[:, 0]
            return new, float(torch.sqrt(torch.mean((mu - base) ** 2)))

        norm = float(torch.sqrt(sum(torch.sum(d * d) for d in direction)))
        if norm == 0.0:
            raise ValueError('the policy-gradient direction is zero: no step to take')
        eta = 1e-3 / norm
        for _ in range(corrections + 1):
            rms = moved(eta)[1]
            if rms == 0.0:
                raise ValueError('the step does not change the actor on the support states')
            eta *= delta / rms
        return moved(eta)[0]


def pg_actors(agent: Any, cfg: Any, episodes: Sequence[Any], noise: Sequence[np.ndarray],
              exploration: Exploration, deltas: Sequence[float] = DELTAS
              ) -> dict[float, tuple[Any, float]]:
    """Adapt by one policy-gradient step per size in ``deltas``: ``{delta: (actor, mean_shift)}``.

    ``episodes`` are recorded support episodes and ``noise`` their noise, step by step.
    """
    from tmaml_planner.learning.task_adaptation import _actor_of, task_data
    data = task_data(agent, episodes, cfg.reward_scale)
    x = torch.from_numpy(np.concatenate([np.asarray(n, np.float64) for n in noise])).float()
    if len(x) != len(data):
        raise ValueError(f'{len(x)} noise values for {len(data)} support steps')
    first = torch.zeros(len(x), dtype=torch.bool)
    first[torch.as_tensor(np.cumsum([0, *[len(n) for n in noise[:-1]]]))] = True
    with torch.no_grad():
        mu0 = agent.actor(data.state)[:, 0]
        adv = data.ret[:, 0] - agent.critic(data.state, mu0[:, None])[:, 0]
    adv = (adv - adv.mean()) / (adv.std() + 1e-8)
    params = {k: p.detach().clone().requires_grad_(True)
              for k, p in agent.actor.named_parameters()}
    direction = pg_direction(agent, params, data.state, mu0 + x, first, adv,
                             exploration.c, exploration.std)
    out = {}
    for d in deltas:
        new = step_along(agent, params, direction, data.state, d)
        actor = _actor_of(agent, new)
        with torch.no_grad():
            shift = float(torch.mean(actor(data.state)[:, 0] - mu0))
        out[d] = (actor, shift)
    return out


def study_run(path: str, tasks: int, shots: int, eval_episodes: int,
              deltas: Sequence[float] = DELTAS) -> list[dict[str, Any]]:
    """Body of one Ray task: one run on the first ``tasks`` layout-C tasks (module doc)."""
    from intersection_sim.tasks import make_task
    from tmaml_planner.learning.few_shot import _period, run_task
    torch.set_num_threads(experiments.EVAL_TASK_CPUS)
    agent, cfg = ga.load_adaptable(path)
    rows: list[dict[str, Any]] = []
    for i in range(tasks):
        task = make_task(ga.SET, i)
        actors: dict[str, Any] = {ga.UNADAPTED: agent.actor}
        shifts: dict[str, float] = {}
        timeouts = 0
        for source, t in ((ga.SET, task), ('control', make_task(ga.CONTROL_SET, i))):
            rng = np.random.default_rng([cfg.seed, t.seed])
            noise = RecordedNoise(Exploration.of(cfg.ddpg, _period(cfg)))
            eps = run_task(agent.actor, cfg, t, range(shots), noise=(noise, rng))
            timeouts += sum(not e.terminals[-1] for e in eps if len(e.terminals))
            per_ep = [np.asarray(noise.history[j]) for j in range(len(eps))]
            for d, (actor, shift) in pg_actors(agent, cfg, eps, per_ep, noise,
                                               deltas).items():
                actors[variant(source, d)] = actor
                shifts[variant(source, d)] = shift
        rows += ga.evaluate_rows(cfg, task, actors, eval_episodes, timeouts,
                                 {name: {'mean_shift': shifts.get(name, 0.0)}
                                  for name in (*actors, ga.ALWAYS_GO)})
    return rows


def summarise(per_run: dict[str, list[list[dict[str, Any]]]],
              deltas: Sequence[float] = DELTAS) -> list[dict[str, Any]]:
    """Return ``gated_adaptation``'s table per step size, with each step's mean shift.

    ``mean_shift`` and ``control_mean_shift``: the seed mean of each run's mean over tasks;
    ``shift_positive``: in how many (run, task) pairs the layout-C step made the actor
    accelerate more, of how many.
    """
    table = ga.summarise(per_run, deltas, variant, 'delta')
    for row in table:
        runs = per_run[row['policy']]
        for key, source in (('mean_shift', ga.SET), ('control_mean_shift', 'control')):
            row[key] = experiments.mean_ci([float(np.mean(list(ga.per_task(
                r, variant(source, row['delta']), 'mean_shift').values()))) for r in runs])
        shifts = [v for r in runs
                  for v in ga.per_task(r, variant(ga.SET, row['delta']), 'mean_shift').values()]
        row['shift_positive'] = [sum(v > 0 for v in shifts), len(shifts)]
    return table


def markdown(result: dict[str, Any]) -> str:
    """Return the study's table in Markdown, then the step's direction per row."""
    text = ga.markdown(result, 'A policy-gradient step on the support returns, behind the gate',
                       lambda r: f'PG step, {r["delta"]} m/s^2 RMS')
    lines = ['| model | step (m/s^2 RMS) | mean action change, C / control (m/s^2) | '
             'C steps that accelerate |', '|---|---|---|---|']
    for r in result['table']:
        m, c = r['mean_shift'], r['control_mean_shift']
        lines.append(f'| {r["name"]} | {r["delta"]} | {m[0]:+.3f} [{m[1]:+.3f}, {m[2]:+.3f}]'
                     f' / {c[0]:+.3f} [{c[1]:+.3f}, {c[2]:+.3f}] | '
                     f'{r["shift_positive"][0]} of {r["shift_positive"][1]} |')
    return text + '\n' + '\n'.join(lines) + '\n'


def run(opts: ga.Options) -> dict[str, Any]:
    """Adapt, evaluate, summarise; write ``docs/results/pg_adaptation/``."""
    protocol = {'set': ga.SET, 'control': ga.CONTROL_SET, 'deltas': list(DELTAS),
                'tasks': opts.tasks, 'shots': opts.shots, 'eval': opts.eval}
    return ga.run_study('pg_adaptation', study_run, opts, protocol, summarise, markdown,
                        key={'script': code_of(Path(__file__).read_text())})


if __name__ == '__main__':
    run(tyro.cli(ga.Options, description=__doc__))
