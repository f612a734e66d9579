"""The paper's Table 2 comparison with the light ``default`` network: features, cell, encoding.

Each variant is the ``default`` preset with one change (``topnet train --set``), fine-tuned
from one model file (``--init-from`` with ``--init-partial``: the weights whose name and shape
fit are taken, the rest start fresh, e.g. the first layer for another feature set) for the
same number of iterations on the same simulated frames, then scored with ``topnet eval`` on a
held-out set (and, for the record, a second one). Runs and scores are kept in OUT, so a
second call skips what is done. It prints the table in the paper's column order (Cars,
Cyclists, Pedestrians; BEV AP11 moderate).

    python bench/table2.py --data data/sim1000 --test data/sim31337 \\
        --record ../shared/kitti-real --init-from runs/chunk8.pt --out runs/table2

Run by hand (hours of one CPU thread); the figures in the README come from it.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

# name -> --set items (the default preset is F1, 15 cm, B1 with the heading bin).
VARIANTS: dict[str, tuple[str, ...]] = {
    'F1-15-B1h': (),
    'F2-15-B1h': ('features=F2',),
    'F3-15-B1h': ('features=F3',),
    'F1*-15-B1h': ('features=F1star',),
    'F1-10-B1h': ('cell_size=0.10',),
    'F1-15-B1': ('heading_classifier=False',),
    'F1-15-B2h': ('box_encoding=B2',),
    'F1-15-B2': ('box_encoding=B2', 'heading_classifier=False'),
    'F1-15-B3h': ('box_encoding=B3',),
}
# The paper's column order.
CLASSES = ('Car', 'Cyclist', 'Pedestrian')


def _run(cmd: list[str], log: Path) -> None:
    print('+', ' '.join(cmd), flush=True)
    with log.open('a') as out:
        done = subprocess.run(cmd, stdout=out, stderr=subprocess.STDOUT, check=False)
    if done.returncode != 0:
        sys.exit(f'failed ({done.returncode}), see {log}: {" ".join(cmd)}')


def _moderate(path: Path) -> dict[str, float | None]:
    scores = json.loads(path.read_text())
    return {c: scores.get(c, {}).get('bev', {}).get('ap11', [None] * 3)[1] for c in CLASSES}


def _reset_copy(model_file: Path, prefix: str, out: Path) -> Path:
    """A copy of ``model_file`` in ``out`` whose weights named ``prefix``* are drawn afresh as
    BoxPredictor draws its regression layers (normal, std 0.001, seed 0; biases 0)."""
    import torch

    saved = torch.load(model_file, map_location='cpu', weights_only=True)
    weights = saved['state_dict']
    names = sorted(n for n in weights if n.startswith(prefix))
    if not names:
        sys.exit(f'--reset {prefix}: no weights of {model_file} start with it')
    generator = torch.Generator().manual_seed(0)
    for name in names:
        old = weights[name]
        weights[name] = (
            torch.randn(old.shape, generator=generator) * 0.001
            if name.endswith('weight')
            else torch.zeros_like(old)
        )
    out.mkdir(parents=True, exist_ok=True)
    copy = out / f'{model_file.stem}-reset.pt'
    torch.save(saved, copy)
    print(f'{model_file} with {", ".join(names)} drawn afresh: {copy}')
    return copy


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('--data', type=Path, required=True, help='training KITTI folder')
    parser.add_argument('--test', type=Path, required=True, help='KITTI folder scored')
    parser.add_argument('--record', type=Path, help='second KITTI folder scored (replicated)')
    parser.add_argument('--replicate', type=int, default=40, help='for --record (default 40)')
    parser.add_argument('--init-from', type=Path, required=True, help='model file to start at')
    parser.add_argument('--out', type=Path, required=True)
    parser.add_argument('--iters', type=int, default=1000)
    parser.add_argument('--lr', type=float, default=0.001)
    parser.add_argument('--seeds', default='1', help='comma-separated (default 1)')
    parser.add_argument('--variants', default=','.join(VARIANTS), help='comma-separated names')
    parser.add_argument(
        '--reset',
        metavar='PREFIX',
        help='redraw the weights named PREFIX* of --init-from first (the control run: '
        "'roi_heads.predictor.rotated' starts B1's regression layer fresh, as B2 and B3 must)",
    )
    parser.add_argument('--report-only', action='store_true', help='print what is scored')
    args = parser.parse_args()
    if args.reset:
        args.init_from = _reset_copy(args.init_from, args.reset, args.out)
    os.environ.setdefault('OMP_NUM_THREADS', '1')
    topnet = [sys.executable, '-m', 'topnet_ros']
    names = [n for n in args.variants.split(',') if n]
    for name in names:
        if name not in VARIANTS:
            sys.exit(f'unknown variant {name!r}; known: {", ".join(VARIANTS)}')
    seeds = [int(s) for s in args.seeds.split(',')]
    args.out.mkdir(parents=True, exist_ok=True)
    rows = []
    for name in names:
        for seed in seeds:
            run = args.out / f'{name.replace("*", "star")}-s{seed}'
            model, log = run / 'model.pt', args.out / f'{run.name}.log'
            if not args.report_only and not model.exists():
                cmd = [
                    *topnet,
                    'train',
                    '--data',
                    str(args.data),
                    '--out',
                    str(run),
                    '--preset',
                    'default',
                    '--init-from',
                    str(args.init_from),
                    '--init-partial',
                    '--iters',
                    str(args.iters),
                    '--lr',
                    str(args.lr),
                    '--warmup',
                    '100',
                    '--seed',
                    str(seed),
                    '--workers',
                    '1',
                    '--val-every',
                    '0',
                    '--grid-cache',
                    str(args.out / 'cache'),
                    '--threads',
                    '1',
                    '--no-progress',
                ]
                for item in VARIANTS[name]:
                    cmd += ['--set', item]
                _run(cmd, log)
            scored = {}
            for kind, folder, extra in (
                ('test', args.test, []),
                ('record', args.record, ['--replicate', str(args.replicate)]),
            ):
                if folder is None:
                    continue
                result = run / f'{kind}.json'
                if not args.report_only and not result.exists():
                    _run(
                        [
                            *topnet,
                            'eval',
                            '--data',
                            str(folder),
                            '--model',
                            str(model),
                            '--threads',
                            '1',
                            *extra,
                            '--json',
                            str(result),
                        ],
                        log,
                    )
                if result.exists():
                    scored[kind] = _moderate(result)
            rows.append((name, seed, scored))

    def cell(value: float | None) -> str:
        return '-' if value is None else f'{value:.1f}'

    head = ' / '.join(CLASSES)
    print(f'\nBEV AP11 moderate ({head}), {args.iters} iterations from {args.init_from}')
    print(f'{"variant":<12} {"seed":>4}  {"test: " + args.test.name:<24} record')
    for name, seed, scored in rows:
        parts = [
            ' / '.join(cell(v) for v in scored[k].values()) if k in scored else '-'
            for k in ('test', 'record')
        ]
        print(f'{name:<12} {seed:>4}  {parts[0]:<24} {parts[1]}')


if __name__ == '__main__':
    main()
