"""The README's generated blocks: filled by `experiments.py report`, in step with results.json."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest
from script_loader import load_script

ROOT = Path(__file__).resolve().parents[1]
START = '<!-- generated: experiments.py report --preset {}: {} -->'
END = '<!-- end generated -->'


@pytest.fixture(scope='module')
def ex():
    return load_script('experiments', 'script_experiments_readme')


def _doc(*blocks: tuple[str, str, str]) -> str:
    lines = ['# Title', '', 'Prose before.']
    for preset, part, body in blocks:
        lines += ['', START.format(preset, part), body, END, '', f'Prose after {part}.']
    return '\n'.join(lines) + '\n'


def test_only_the_presets_blocks_are_filled_and_a_second_fill_changes_nothing(ex):
    text = _doc(('full', 'table', 'old table'), ('cleanrl', 'table', 'other preset'),
                ('full', 'claims', 'old\nclaims\nover lines'))
    parts = {'table': ['| a |', '|---|', '| 1 |'], 'claims': ['new claims'], 'figures': []}
    new, filled = ex.sync_readme(text, 'full', parts)
    assert filled == ['table', 'claims']
    assert new == _doc(('full', 'table', '| a |\n|---|\n| 1 |'),
                       ('cleanrl', 'table', 'other preset'), ('full', 'claims', 'new claims'))
    assert ex.sync_readme(new, 'full', parts) == (new, ['table', 'claims'])
    assert ex.sync_readme(text, 'meta', parts) == (text, [])


def test_a_bad_block_stops_with_the_line_and_the_fix(ex):
    parts = {'table': ['x']}
    with pytest.raises(SystemExit, match=r"line 5: the results of --preset full have no part "
                                         r"'curves'; the parts are table"):
        ex.sync_readme(_doc(('full', 'curves', 'y')), 'full', parts)
    unterminated = _doc(('full', 'table', 'y')).replace(END, 'no end here')
    with pytest.raises(SystemExit, match=r"block full: table has no '<!-- end generated -->'"):
        ex.sync_readme(unterminated, 'full', parts)
    # An unterminated block of another preset is an error too: its end is unknown.
    with pytest.raises(SystemExit, match='has no'):
        ex.sync_readme(unterminated, 'cleanrl', parts)
    with pytest.raises(SystemExit, match='is not a generated-block start'):
        ex.sync_readme('<!-- generated: experiments.py report --preset full -->\n', 'full',
                       parts)


def test_results_md_is_what_the_parts_render_and_the_readme_links_figures_from_the_root(ex):
    results = json.loads((ROOT / 'docs/results/learning/results.json').read_text())
    parts = ex.markdown_parts(results)
    assert list(parts)[:3] == ['summary', 'table', 'learning']
    assert list(parts)[-1] == 'figures'
    # The committed results.md was rendered by the same code from that results.json.
    assert ex.markdown(results) == (ROOT / 'docs/results/learning/results.md').read_text()
    linked = ex.markdown_parts(results, figure_dir='docs/results/learning/')['figures']
    assert linked and all(re.fullmatch(r'!\[(.+)\]\(docs/results/learning/\1\)', f)
                          for f in linked)
    assert all((ROOT / re.search(r'\((.+)\)', f).group(1)).exists() for f in linked)


def test_update_readme_and_the_readme_command_write_the_blocks(ex, tmp_path, monkeypatch,
                                                                capsys):
    results = json.loads((ROOT / 'docs/results/learning/results.json').read_text())
    readme = tmp_path / 'README.md'
    readme.write_text(_doc(('learning', 'table', 'stale'), ('full', 'table', 'kept')))
    assert ex.update_readme('learning', results, readme) == ['table']
    table = '\n'.join(ex.markdown_parts(results)['table'])
    assert readme.read_text() == _doc(('learning', 'table', table), ('full', 'table', 'kept'))
    monkeypatch.setattr(ex, 'RESULTS', tmp_path / 'results')
    with pytest.raises(SystemExit, match='readme: .*results.json does not exist; run '
                                         '`experiments.py report --preset learning` first'):
        ex.cmd_readme('learning', readme)
    (tmp_path / 'results' / 'learning').mkdir(parents=True)
    (tmp_path / 'results' / 'learning' / 'results.json').write_text(json.dumps(results))
    capsys.readouterr()
    assert ex.cmd_readme('learning', readme) == ['table']
    assert 'filled the learning blocks table (unchanged)' in capsys.readouterr().out
    (tmp_path / 'results' / 'meta').mkdir()
    (tmp_path / 'results' / 'meta' / 'results.json').write_text(json.dumps(results))
    assert ex.cmd_readme('meta', readme) == []
    assert 'has no generated block of --preset meta' in capsys.readouterr().out


def test_the_committed_readme_blocks_are_what_the_committed_results_render(ex):
    """Every generated number in the README comes from a committed results.json."""
    text = (ROOT / 'README.md').read_text()
    presets = sorted(set(re.findall(r'^<!-- generated: experiments\.py report --preset (\S+): ',
                                    text, re.M)))
    assert {'full', 'cleanrl', 'learning'} <= set(presets), presets  # Tab. 1, ratio, targets
    for preset in presets:
        results = json.loads((ROOT / 'docs' / 'results' / preset / 'results.json').read_text())
        parts = ex.markdown_parts(results, figure_dir=f'docs/results/{preset}/')
        new, filled = ex.sync_readme(text, preset, parts)
        assert filled, preset
        assert new == text, (f'the README blocks of --preset {preset} are not what its '
                             f'results.json renders: run `experiments.py readme --preset '
                             f'{preset}`')
