"""Seeded fuzz of the bag readers: a recorded bag corrupted many ways, every entry point tried.

A small bag recorded by the project's BagWriter (three episodes, small chunks) is truncated at
random offsets, has random bytes flipped or zeroed, is replaced by zeros, garbage, a 0-byte
or a sparse 64 GiB file, loses its metadata.yaml or gets a lying one (wrong counts, wrong file
names, another storage, garbage YAML). For each corruption every reader entry point is
called: ``bag_eval`` (closed loop with the rule-based policy), trainer_node's loader
(:meth:`BagTrainer.add_bags`, what the node calls) and ``bag_info``. Each either salvages
(what it reads is exactly what was written, and a loss comes with a warning) or refuses with
one line (exit code 2 for the tools, a one-line ``error`` for the loader), within a time
bound, never with a traceback. The tools run in process (``main`` catching SystemExit,
output captured); a few cases also run the installed console scripts as a user would.
"""

from __future__ import annotations

import os
import random
import subprocess
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest

pytest.importorskip('rclpy')
pytest.importorskip('tmaml_msgs')

import yaml  # noqa: E402
from exploration_bags import OUExplorer, record_exploration_bag  # noqa: E402

from intersection_sim.bags import BagError, read_bag  # noqa: E402
from tmaml_planner.cli import bag_eval, bag_info  # noqa: E402
from tmaml_planner.cli.launcher import isolated_env, ros2_executable  # noqa: E402
from tmaml_planner.learning.agents import DDPGConfig  # noqa: E402
from tmaml_planner.learning.bag_training import BagTrainer  # noqa: E402
from tmaml_planner.learning.sim_training import TrainConfig  # noqa: E402

pytestmark = [pytest.mark.ros, pytest.mark.timeout(60)]
SEED = 8_2024
TIME_BOUND_S = 10.0          # per entry point and case (each takes well under a second)
HUGE = 64 * 2**30            # bytes of the sparse files


@dataclass(frozen=True)
class Case:
    """One corruption: ``kind`` and its parameters (offsets as fractions of the file)."""

    name: str
    kind: str
    at: float = 0.0
    bit: int = 0
    span: int = 0
    keep_meta: bool = False


def _cases() -> list[Case]:
    rng = random.Random(SEED)
    out = []
    for i in range(20):
        out.append(Case(f'cut-{i}', 'cut', at=rng.random(), keep_meta=i < 4))
    for i in range(36):
        out.append(Case(f'flip-{i}', 'flip', at=rng.random(), bit=rng.randrange(8),
                        keep_meta=i % 2 == 0))
    for i in range(12):
        out.append(Case(f'cut-flip-{i}', 'cut+flip', at=rng.random(), bit=rng.randrange(8)))
    for i in range(8):
        out.append(Case(f'zero-range-{i}', 'zero-range', at=rng.random(),
                        span=rng.randrange(1, 20_000), keep_meta=i % 2 == 0))
    for i, at in enumerate((0.002, 0.999)):       # the header, the summary
        out.append(Case(f'flip-end-{i}', 'flip', at=at, bit=rng.randrange(8), keep_meta=True))
    out += [Case('zeroed', 'zeroed', keep_meta=True), Case('zeroed-alone', 'zeroed'),
            Case('sparse-tail', 'sparse-tail', at=0.55), Case('sparse-zeros', 'sparse-zeros'),
            Case('empty', 'empty', keep_meta=True), Case('empty-alone', 'empty'),
            Case('garbage', 'garbage'), Case('no-metadata', 'intact'),
            Case('meta-counts', 'meta-counts', keep_meta=True),
            Case('meta-files', 'meta-files', keep_meta=True),
            Case('meta-storage', 'meta-storage', keep_meta=True),
            Case('meta-garbage', 'meta-text', keep_meta=True),
            Case('meta-list', 'meta-list', keep_meta=True),
            Case('meta-cut', 'meta-cut', keep_meta=True),
            Case('meta-binary', 'meta-binary', keep_meta=True)]
    return out


CASES = _cases()


@dataclass(frozen=True)
class Original:
    bag: Path
    data: bytes                       # the MCAP file
    meta: str                         # metadata.yaml
    name: str                         # the MCAP file's name
    records: frozenset[tuple[str, int, bytes]]


@pytest.fixture(scope='module')
def original(tmp_path_factory) -> Original:
    """Record three short episodes in 8 KiB chunks (about 20 chunks, 170 KB)."""
    bag = tmp_path_factory.mktemp('fuzz') / 'bag'
    record_exploration_bag(bag, [1, 2, 3], OUExplorer(mean=1.5, sigma=0.5), noise_seed=0,
                           chunk_size=8 * 1024)
    mcap = next(bag.glob('*.mcap'))
    contents = read_bag(bag)
    return Original(bag, mcap.read_bytes(), (bag / 'metadata.yaml').read_text(), mcap.name,
                    frozenset(_records(contents)))


@pytest.fixture(scope='module')
def trainer() -> BagTrainer:
    """trainer_node's BagTrainer, small (one for every case: each bag has its own path)."""
    return BagTrainer(TrainConfig(algorithm='ddpg', torch_threads=1,
                                  ddpg=DDPGConfig(hidden=(16, 16), batch_size=16)))


def _records(contents: Any) -> list[tuple[str, int, bytes]]:
    return [(m.topic, m.log_time_ns, m.raw) for _, m in contents.ordered()]


def corrupt(case: Case, o: Original, root: Path) -> Path:
    """Write the corrupted bag of ``case`` under ``root``; return the path to read."""
    bag = root / 'bag'
    bag.mkdir()
    mcap = bag / o.name
    data = bytearray(o.data)
    at = int(case.at * len(data))
    meta: str | bytes | None = o.meta if case.keep_meta else None
    info = yaml.safe_load(o.meta)
    if case.kind == 'cut':
        data = data[:at]
    elif case.kind == 'flip':
        data[at] ^= 1 << case.bit
    elif case.kind == 'cut+flip':
        data = data[:max(at, 1)]
        data[int(case.at * at)] ^= 1 << case.bit
    elif case.kind == 'zero-range':
        data[at:at + case.span] = bytes(len(data[at:at + case.span]))
    elif case.kind == 'zeroed':
        data = bytearray(len(data))
    elif case.kind == 'empty':
        data = bytearray()
    elif case.kind == 'garbage':
        data = bytearray(random.Random(SEED).randbytes(len(data)))
    elif case.kind == 'meta-counts':
        b = info['rosbag2_bagfile_information']
        b['message_count'] += 1000
        for t in b['topics_with_message_count']:
            t['message_count'] //= 2
        meta = yaml.safe_dump(info)
    elif case.kind == 'meta-files':
        info['rosbag2_bagfile_information']['relative_file_paths'] = ['other_0.mcap']
        meta = yaml.safe_dump(info)
    elif case.kind == 'meta-storage':
        info['rosbag2_bagfile_information']['storage_identifier'] = 'sqlite3'
        meta = yaml.safe_dump(info)
    elif case.kind == 'meta-text':
        meta = 'rosbag2_bagfile_information: {version: [9\n  : ]]'
    elif case.kind == 'meta-list':
        meta = '- 1\n- 2\n'
    elif case.kind == 'meta-cut':
        meta = o.meta[:len(o.meta) // 3]
    elif case.kind == 'meta-binary':
        meta = random.Random(SEED).randbytes(500)
    mcap.write_bytes(bytes(data))
    if case.kind == 'sparse-tail':
        mcap.write_bytes(o.data[:at])
        os.truncate(mcap, HUGE)
    elif case.kind == 'sparse-zeros':
        mcap.write_bytes(b'')
        os.truncate(mcap, HUGE)
    if isinstance(meta, str):
        (bag / 'metadata.yaml').write_text(meta)
    elif isinstance(meta, bytes):
        (bag / 'metadata.yaml').write_bytes(meta)
    return bag


def _call(main: Any, argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str,
                                                                                     str, float]:
    t0 = time.monotonic()
    try:
        main(argv)
        code = 0
    except SystemExit as exc:
        code = int(exc.code or 0)
    out = capsys.readouterr()
    return code, out.out, out.err, time.monotonic() - t0


def _assert_tool(prog: str, code: int, out: str, err: str, took: float) -> None:
    """Exit 0 or 2, in time, no traceback, stderr only the tool's lines (one when 2)."""
    assert 'Traceback' not in out + err, err
    assert took < TIME_BOUND_S, f'{prog} took {took:.1f} s'
    assert code in (0, 2), (code, err)
    lines = err.strip().splitlines()
    assert all(line.startswith(f'{prog}: ') for line in lines), err
    if code == 2:
        assert len(lines) == 1 and lines[0].startswith(f'{prog}: error: '), err


@pytest.mark.parametrize('case', CASES, ids=[c.name for c in CASES])
def test_every_reader_salvages_or_refuses_in_one_line(case, original, trainer, tmp_path,
                                                      capsys) -> None:
    path = corrupt(case, original, tmp_path)
    # read_bag (under all three): what it returns was written, byte for byte; a loss is said.
    t0 = time.monotonic()
    try:
        got = read_bag(path)
    except BagError as exc:
        refused, lost = str(exc), True
    else:
        refused = ''
        records = _records(got)
        assert set(records) <= original.records, 'a recorded value changed'
        lost = len(records) < len(original.records) or not got.complete
        assert not lost or got.warnings, 'messages lost without a warning'
    assert time.monotonic() - t0 < TIME_BOUND_S

    code, out, err, took = _call(bag_eval.main, ['closed-loop', str(path), '--policy',
                                                 'rule_based'], capsys)
    _assert_tool('bag_eval', code, out, err, took)
    if refused:
        assert code == 2
    elif code == 0 and lost:
        assert 'bag_eval: warning: ' in err

    code, out, err, took = _call(bag_info.main, [str(path)], capsys)
    _assert_tool('bag_info', code, out, err, took)
    if code == 0 and lost and not refused:
        assert 'Status:         recovered' in out or '\nWarnings:\n' in out

    t0 = time.monotonic()
    [report] = trainer.add_bags([path])
    assert time.monotonic() - t0 < TIME_BOUND_S
    if report.error:
        assert '\n' not in report.error and 'Traceback' not in report.error
    elif refused:
        pytest.fail(f'read_bag refused the bag ({refused}) but the trainer used it')
    else:
        assert report.ok and report.episodes > 0
        assert not lost or report.warnings


@pytest.mark.timeout(120)
@pytest.mark.parametrize('name', ['flip-0', 'zeroed-alone', 'meta-garbage'])
def test_the_installed_tools_never_show_a_traceback(name, original, tmp_path) -> None:
    """The console scripts as a user runs them: exit 0 or 2, only their own lines on stderr."""
    case = next(c for c in CASES if c.name == name)
    path = corrupt(case, original, tmp_path)
    for argv in (['bag_eval', 'closed-loop', str(path), '--policy', 'rule_based'],
                 ['bag_info', str(path)]):
        res = subprocess.run([ros2_executable(), 'run', 'tmaml_planner', *argv],
                             env=isolated_env(), capture_output=True, text=True, timeout=60)
        assert res.returncode in (0, 2), res.stderr
        assert 'Traceback' not in res.stderr
        lines = res.stderr.strip().splitlines()
        assert all(line.startswith(f'{argv[0]}: ') for line in lines), res.stderr
        if res.returncode == 2:
            assert len(lines) == 1 and lines[0].startswith(f'{argv[0]}: error: ')


def test_the_cases_cover_each_kind_of_damage() -> None:
    kinds = {c.kind for c in CASES}
    assert {'cut', 'flip', 'cut+flip', 'zero-range', 'zeroed', 'empty', 'garbage', 'intact',
            'sparse-tail', 'sparse-zeros', 'meta-counts', 'meta-files', 'meta-text'} <= kinds
    assert len(CASES) >= 90
