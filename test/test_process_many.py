"""``startracker-align process BAG [BAG ...] --output-dir DIR``: several bags, serially, on
local worker processes (``--jobs``) and on a dask ``LocalCluster`` (``--scheduler``).

Every file of every bag must equal, byte for byte, what the single-bag command writes for that
bag; a bad bag among good ones is reported in one line and the others complete (exit 2).
The single-bag reference files are made once per module, in-process through ``cli.main``; the
multi-bag runs go through the command line (``sys.executable -m startracker_align.cli``).
"""

from __future__ import annotations

import os
from pathlib import Path
import subprocess
import sys

import pytest

pytest.importorskip('rclpy')

from startracker_align import cli  # noqa: E402
from startracker_align.core.config import AlignmentConfig  # noqa: E402
from startracker_align.core.simulator import load_scenario  # noqa: E402
from startracker_align.offline import many  # noqa: E402
from startracker_align.offline.simulate import write_scenario_bag  # noqa: E402
from test_cli import params_text  # noqa: E402

REPO_ROOT = Path(__file__).resolve().parent.parent
PARAMS = params_text()  # the single-bag tests' parameter file
#: (bag name, scenario seed, duration s, storage): the paper scenario, 10 Hz.
GOOD_BAGS = (
    ('seed1_1s', 1, 1.0, 'mcap'),
    ('seed7_2s', 7, 2.0, 'mcap'),
    ('seed11_1p5s', 11, 1.5, 'sqlite3'),
)
EXPOSURES = {'seed1_1s': 10, 'seed7_2s': 20, 'seed11_1p5s': 15}
OUTPUT_SUFFIXES = ('.json', '.history.csv', '.attitude.csv', '.png')
ALL_OUTPUTS = ('--history', '--attitude', '--plot')


def run_cli(*args: str | Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, '-m', 'startracker_align.cli', *map(str, args)],
        cwd=REPO_ROOT, env=dict(os.environ), capture_output=True, text=True, timeout=120,
    )


@pytest.fixture(scope='module')
def work(tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = tmp_path_factory.mktemp('many')
    (d / 'params.yaml').write_text(PARAMS)
    for name, seed, duration_s, storage in GOOD_BAGS:
        write_scenario_bag(load_scenario('paper', {'seed': seed}), duration_s, d / name, storage)
    # a bag whose storage is overwritten in the middle (as test_cli's corrupt case)
    write_scenario_bag(load_scenario('paper'), 0.5, d / 'corrupt', 'mcap')
    f = d / 'corrupt' / 'corrupt_0.mcap'
    data = bytearray(f.read_bytes())
    data[40:-40] = b'\xab' * (len(data) - 80)
    f.write_bytes(bytes(data))
    return d


@pytest.fixture(scope='module')
def reference(work: Path) -> Path:
    """The single-bag command's files for every good bag, named as ``--output-dir`` names
    them."""
    ref = work / 'reference'
    ref.mkdir()
    for name, *_ in GOOD_BAGS:
        code = cli.main(['process', str(work / name), '--params', str(work / 'params.yaml'),
                         '--output', str(ref / f'{name}.json'),
                         '--history', str(ref / f'{name}.history.csv'),
                         '--attitude', str(ref / f'{name}.attitude.csv'),
                         '--plot', str(ref / f'{name}.png')])
        assert code == 0
    return ref


def assert_same_files(out_dir: Path, reference: Path, names: list[str]) -> None:
    """``out_dir`` holds exactly the four files of each bag in ``names``, equal byte for byte
    to the single-bag command's."""
    expected = sorted(f'{n}{s}' for n in names for s in OUTPUT_SUFFIXES)
    assert sorted(p.name for p in out_dir.iterdir()) == expected
    for file_name in expected:
        assert (out_dir / file_name).read_bytes() == (reference / file_name).read_bytes(), \
            file_name


def table_rows(stdout: str) -> dict[str, str]:
    """Summary table rows by bag (first column), header and count line excluded."""
    lines = stdout.strip().splitlines()
    assert lines[0].split()[:3] == ['bag', 'trackers', 'exposures']
    return {line.split()[0]: line for line in lines[1:-1]}


@pytest.mark.parametrize('jobs', [1, 2])
def test_jobs_give_the_single_bag_files_byte_for_byte(
    tmp_path: Path, work: Path, reference: Path, jobs: int
) -> None:
    out = tmp_path / 'out'  # created by the command
    bags = [work / name for name, *_ in GOOD_BAGS]
    res = run_cli('process', *bags, '--params', work / 'params.yaml', '--output-dir', out,
                  *ALL_OUTPUTS, '--jobs', str(jobs))
    assert res.returncode == 0, res.stderr
    assert res.stderr == ''  # no failure, no progress bar (stderr is not a terminal)
    assert_same_files(out, reference, [name for name, *_ in GOOD_BAGS])
    rows = table_rows(res.stdout)
    assert sorted(rows) == sorted(str(b) for b in bags)
    for name, *_ in GOOD_BAGS:
        cells = rows[str(work / name)].split()
        assert cells[1:4] == ['st2', 'vs', 'st1']
        assert int(cells[4]) == EXPOSURES[name]
        assert cells[-1] == 'ok'
    assert res.stdout.strip().splitlines()[-1] == '3 bags: 3 processed, 0 failed'


def test_a_bad_bag_among_good_ones_is_reported_and_the_others_complete(
    tmp_path: Path, work: Path, reference: Path
) -> None:
    out = tmp_path / 'out'
    good = [name for name, *_ in GOOD_BAGS]
    bags = [work / good[0], work / 'corrupt', work / good[1], work / 'missing', work / good[2]]
    res = run_cli('process', *bags, '--params', work / 'params.yaml', '--output-dir', out,
                  *ALL_OUTPUTS, '--jobs', '2')
    assert res.returncode == 2, (res.stdout, res.stderr)
    assert 'Traceback' not in res.stderr
    errors = sorted(res.stderr.strip().splitlines())  # one line per bad bag, in finish order
    assert len(errors) == 2, res.stderr
    corrupt_line, missing_line = errors
    assert corrupt_line.startswith(f'startracker-align process: error: {work / "corrupt"}: ')
    assert 'cannot read bag' in corrupt_line
    assert missing_line.startswith(f'startracker-align process: error: {work / "missing"}: ')
    assert 'bag not found' in missing_line
    assert_same_files(out, reference, good)  # nothing for the bad bags, nothing half-written
    rows = table_rows(res.stdout)
    assert 'failed: cannot read bag' in rows[str(work / 'corrupt')]
    assert 'failed: bag not found' in rows[str(work / 'missing')]
    assert all(rows[str(work / n)].endswith(' ok') for n in good)
    assert res.stdout.strip().splitlines()[-1] == '5 bags: 3 processed, 2 failed'


def test_scheduler_local_cluster_gives_the_same_files(
    tmp_path: Path, work: Path, reference: Path
) -> None:
    distributed = pytest.importorskip(
        'distributed', reason='dask.distributed (the optional extra "cluster") not installed')
    out = tmp_path / 'out'
    good = [name for name, *_ in GOOD_BAGS]
    bags = [work / good[0], work / 'corrupt', work / good[1], work / good[2]]
    with distributed.LocalCluster(processes=True, n_workers=2, threads_per_worker=1,
                                  host='127.0.0.1', scheduler_port=0, dashboard_address=None,
                                  silence_logs=40) as cluster:
        res = run_cli('process', *bags, '--params', work / 'params.yaml', '--output-dir', out,
                      *ALL_OUTPUTS, '--scheduler', cluster.scheduler_address)
    assert res.returncode == 2, (res.stdout, res.stderr)
    (line,) = res.stderr.strip().splitlines()
    assert line.startswith(f'startracker-align process: error: {work / "corrupt"}: cannot read')
    assert_same_files(out, reference, good)
    assert res.stdout.strip().splitlines()[-1] == '4 bags: 3 processed, 1 failed'


def die_on_killer(job: many.BagJob) -> many.BagOutcome:
    """Run in a worker process: end that process on a bag named ``killer*`` (as a crash in a C
    extension or the OOM killer would), process any other bag normally."""
    if Path(job.bag).name.startswith('killer'):
        os._exit(70)
    return many.process_one(job)


def test_a_worker_that_dies_fails_its_bag_only(tmp_path: Path, work: Path,
                                               reference: Path) -> None:
    good = [name for name, *_ in GOOD_BAGS]
    (tmp_path / 'killer').symlink_to(work / good[0])
    out = tmp_path / 'out'
    out.mkdir()
    bags = [work / good[0], tmp_path / 'killer', work / good[1], work / good[2]]
    cfg = AlignmentConfig.from_yaml(work / 'params.yaml')
    jobs = many.make_jobs(bags, cfg, 'builtin', out, history=True, attitude=True, plot=True)
    done: list[many.BagOutcome] = []
    outcomes = many.run_local(jobs, 2, done.append, work=die_on_killer)
    assert [o.bag for o in outcomes] == [str(b) for b in bags]  # job order
    assert sorted(o.bag for o in done) == sorted(str(b) for b in bags)  # each reported once
    assert [o.ok for o in outcomes] == [True, False, True, True]
    assert 'worker process died while processing this bag, twice' in outcomes[1].error
    assert_same_files(out, reference, good)


def test_scheduler_without_distributed_is_one_clear_line(
    tmp_path: Path, work: Path, monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.setitem(sys.modules, 'distributed', None)  # `import distributed` now fails
    out = tmp_path / 'out'
    code = cli.main(['process', str(work / GOOD_BAGS[0][0]), '--params',
                     str(work / 'params.yaml'), '--output-dir', str(out),
                     '--scheduler', 'tcp://127.0.0.1:8786'])
    assert code == 2
    (line,) = capsys.readouterr().err.strip().splitlines()
    assert line.startswith('startracker-align process: error: --scheduler needs '
                           'dask.distributed, which is not installed')
    assert "pip install 'startracker_align[cluster]'" in line
    assert not out.exists()  # the directory it would have created is not left behind


@pytest.mark.parametrize('extra, fragment', [
    (['--output', 'x.json'], 'argument --output: not allowed with argument --output-dir'),
    (['--history', 'h.csv'], '--history takes no file name with --output-dir'),
    (['--jobs', '0'], 'expected an integer >= 1'),
    (['--jobs', '2', '--scheduler', 'tcp://127.0.0.1:8786'],
     'argument --scheduler: not allowed with argument --jobs'),
])
def test_output_dir_bad_options(
    tmp_path: Path, work: Path, capsys: pytest.CaptureFixture[str], extra: list[str],
    fragment: str
) -> None:
    out = tmp_path / 'out'
    args = ['process', str(work / GOOD_BAGS[0][0]), '--params', str(work / 'params.yaml'),
            '--output-dir', str(out), *extra]
    try:
        code = cli.main(args)
    except SystemExit as exc:  # argparse's own checks
        code = int(exc.code or 0)
    assert code == 2
    (line,) = capsys.readouterr().err.strip().splitlines()
    assert fragment in line, line
    assert not out.exists()


@pytest.mark.parametrize('extra, fragment', [
    ([], '--output OUT.json (one bag) or --output-dir DIR (one or more bags) is required'),
    (['--output', 'x.json', '--jobs', '2'], '--jobs and --scheduler need --output-dir'),
    (['--output', 'x.json', '--history'], '--history needs a file name with --output'),
])
def test_single_bag_form_refuses_the_many_bag_options(
    tmp_path: Path, work: Path, capsys: pytest.CaptureFixture[str], extra: list[str],
    fragment: str
) -> None:
    code = cli.main(['process', str(work / GOOD_BAGS[0][0]), '--params',
                     str(work / 'params.yaml'), *extra])
    assert code == 2
    (line,) = capsys.readouterr().err.strip().splitlines()
    assert line == f'startracker-align process: error: {fragment}'


def test_output_takes_one_bag_only(work: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code = cli.main(['process', str(work / GOOD_BAGS[0][0]), str(work / GOOD_BAGS[1][0]),
                     '--params', str(work / 'params.yaml'), '--output', 'x.json'])
    assert code == 2
    assert 'use --output-dir DIR for several' in capsys.readouterr().err


def test_bags_of_the_same_name_are_refused_before_any_work(
    tmp_path: Path, work: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    (tmp_path / 'a').mkdir()
    other = tmp_path / 'a' / GOOD_BAGS[0][0]  # same name as work/<bag>, another directory
    other.symlink_to(work / GOOD_BAGS[0][0])
    out = tmp_path / 'out'
    code = cli.main(['process', str(work / GOOD_BAGS[0][0]), str(other), '--params',
                     str(work / 'params.yaml'), '--output-dir', str(out)])
    assert code == 2
    (line,) = capsys.readouterr().err.strip().splitlines()
    assert f'would both write {os.path.abspath(out / GOOD_BAGS[0][0])}.json' in line
    assert 'give the bags different names' in line
    assert not out.exists()


@pytest.mark.parametrize('bag, stem', [
    ('/data/rosbag2_2026_01_01-00_00_00', 'rosbag2_2026_01_01-00_00_00'),
    ('/data/run7/', 'run7'),
    ('/data/run7/run7_0.mcap', 'run7_0'),
    ('/data/run7/run7_0.db3', 'run7_0'),
    ('/data/orbit.12.mcap', 'orbit.12'),
    ('/data/.mcap', '.mcap'),
])
def test_outputs_are_named_after_the_bag(bag: str, stem: str) -> None:
    assert many.bag_stem(bag) == stem
    outs = many.bag_outputs(bag, '/results', history=True, attitude=True, plot=True)
    assert outs.paths() == [f'/results/{stem}{s}' for s in OUTPUT_SUFFIXES]
    assert many.bag_outputs(bag, '/results', False, False, False).paths() == [
        f'/results/{stem}.json']


def test_summary_table_rows() -> None:
    ok = many.BagOutcome(bag='b1', error='', trackers=(many.TrackerSummary(
        tracker='st2', reference='st1', frames=20, theta_arcsec=(-60.004, 30.0, -89.996),
        largest_semi_axis_arcsec=4.321),), messages=80)
    bad = many.BagOutcome(bag='b2', error='cannot read bag b2: bad magic')
    assert many.summary_rows([ok, bad]) == [
        ('b1', 'st2 vs st1', '20', '(-60.00, 30.00, -90.00)', '4.32', 'ok'),
        ('b2', '-', '-', '-', '-', 'failed: cannot read bag b2: bad magic'),
    ]
    assert ok.exposures == 20 and bad.exposures == 0 and ok.ok and not bad.ok
    assert many.summary_table([ok, bad]).splitlines()[-1] == '2 bags: 1 processed, 1 failed'
