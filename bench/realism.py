"""Realism report: simulated scans beside the real HDL-64E figures, figure by figure.

    .venv/bin/python bench/realism.py [--frames 30] [--object-frames 120] [--seed 0]
        [--png realism.png] [--json realism.json] [--real-samples ../shared/kitti-samples]
        [--reference ../shared/reference/kitti-real-stats.json]

Computes on simulated frames the statistics measured on real KITTI scans
(kitti-real-stats.md / .json, 12 real frames): points per scan, share in the camera view,
points per beam, elevation, range and reflectance histograms (all points, ground z < -1.5 m,
inside car boxes), missing returns, and points inside car / pedestrian / cyclist boxes grown
by 0.1 m against distance (5 m bins). Each histogram pair gets its total-variation distance
(half the L1 distance of the two normalised histograms: 0 same, 1 disjoint). Prints a table,
checks the targets of the realism issue, and optionally writes a PNG and a JSON of the figures.
With --real-samples it also measures the real sample frames with this code, a check that the
statistics are computed as the reference computed them.
"""

from __future__ import annotations

import os

os.environ.setdefault('OMP_NUM_THREADS', '1')
os.environ.setdefault('OPENBLAS_NUM_THREADS', '1')

import argparse
import json
import math
from dataclasses import replace
from pathlib import Path

import numpy as np

from topnet_ros.data import kitti
from topnet_ros.data.sim.sensor import N_BEAMS
from topnet_ros.data.simulate import SimConfig, simulate_frame
from topnet_ros.kitti_constants import KITTI_CLASSES, KITTI_IMAGE_SIZE

ROOT = Path(__file__).resolve().parent.parent
DEFAULT_REFERENCE = ROOT.parent / 'shared' / 'reference' / 'kitti-real-stats.json'
DEFAULT_SAMPLES = ROOT.parent / 'shared' / 'kitti-samples'

ELEV_EDGES = np.round(np.arange(-26.0, 4.0 + 1e-9, 0.1), 6)
RANGE_EDGES = np.arange(0.0, 121.0, 1.0)
REFL_EDGES = np.round(np.arange(0.0, 1.0 + 1e-9, 0.05), 6)
CLASSES = KITTI_CLASSES
AT_DISTANCES = (10.0, 20.0, 40.0)
# Real slots per beam per revolution (the reference's effective azimuth step).
REAL_SLOTS = 2154.0469757722462


def tv_distance(p: np.ndarray, q: np.ndarray) -> float:
    """Total variation between two histograms (counts or fractions): 0.5 * sum |p - q|."""
    p = np.asarray(p, np.float64)
    q = np.asarray(q, np.float64)
    return 0.5 * float(np.abs(p / p.sum() - q / q.sum()).sum())


def _in_box(points: np.ndarray, box: np.ndarray, grow: float) -> np.ndarray:
    c, s = math.cos(box[6]), math.sin(box[6])
    d = points[:, :3].astype(np.float64) - box[:3]
    lx = c * d[:, 0] + s * d[:, 1]
    ly = -s * d[:, 0] + c * d[:, 1]
    return (
        (np.abs(lx) <= box[3] / 2 + grow)
        & (np.abs(ly) <= box[4] / 2 + grow)
        & (np.abs(d[:, 2]) <= box[5] / 2 + grow)
    )


class Accumulator:
    """Sums the per-scan and per-object statistics of many scans."""

    def __init__(self) -> None:
        self.n_points: list[int] = []
        self.frac_fov: list[float] = []
        self.frac_ground: list[float] = []
        self.per_beam: list[np.ndarray] = []
        self.elev = np.zeros(len(ELEV_EDGES) - 1)
        self.range = np.zeros(len(RANGE_EDGES) - 1)
        self.refl = {k: np.zeros(len(REFL_EDGES) - 1) for k in ('all', 'ground', 'car')}
        self.refl_sum = {k: [0.0, 0, 0] for k in ('all', 'ground', 'car')}  # sum, n, zeros
        self.objects: list[tuple[str, float, int]] = []

    def add_scan(
        self, points: np.ndarray, calib: kitti.Calibration, beam: np.ndarray | None
    ) -> None:
        """One full 360-degree scan (N, 4) float32, velodyne frame."""
        p = points.astype(np.float64)
        self.n_points.append(len(p))
        uv, depth = calib.project_velo_to_image(p[:, :3])
        width, height = KITTI_IMAGE_SIZE
        with np.errstate(invalid='ignore'):
            fov = (depth > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < width) & (uv[:, 1] >= 0)
            fov &= uv[:, 1] < height
        self.frac_fov.append(float(fov.mean()))
        ground = p[:, 2] < -1.5
        self.frac_ground.append(float(ground.mean()))
        if beam is not None:
            self.per_beam.append(np.bincount(beam, minlength=N_BEAMS))
        elev = np.degrees(np.arctan2(p[:, 2], np.hypot(p[:, 0], p[:, 1])))
        self.elev += np.histogram(elev, ELEV_EDGES)[0]
        self.range += np.histogram(np.linalg.norm(p[:, :3], axis=1), RANGE_EDGES)[0]
        self._refl('all', p[:, 3])
        self._refl('ground', p[ground, 3])

    def _refl(self, key: str, values: np.ndarray) -> None:
        self.refl[key] += np.histogram(values, REFL_EDGES)[0]
        acc = self.refl_sum[key]
        acc[0] += float(values.sum())
        acc[1] += len(values)
        acc[2] += int((values == 0).sum())

    def add_objects(
        self,
        points: np.ndarray,
        objects: list[kitti.KittiObject],
        calib: kitti.Calibration,
        car_reflectance: bool = True,
    ) -> None:
        """Points in the label boxes of a scan (grown by 0.1 m), and car reflectance."""
        objs = [o for o in objects if o.type in CLASSES]
        if not objs:
            return
        boxes = kitti.objects_to_boxes(objs, calib, CLASSES)
        for o, box in zip(objs, boxes.data, strict=True):
            dist = float(np.linalg.norm(box[:3]))
            near = np.abs(points[:, 0] - box[0]) < box[3] + box[4] + 1.0
            near &= np.abs(points[:, 1] - box[1]) < box[3] + box[4] + 1.0
            sub = points[near]
            self.objects.append((o.type, dist, int(_in_box(sub, box, 0.1).sum())))
            if o.type == 'Car' and car_reflectance:
                self._refl('car', sub[_in_box(sub, box, 0.0), 3].astype(np.float64))

    def summary(self) -> dict:
        """The figures, in the reference's terms."""
        n = np.asarray(self.n_points, np.float64)
        out: dict = {
            'n_scans': len(n),
            'points_per_scan': {
                'min': float(n.min()),
                'median': float(np.median(n)),
                'max': float(n.max()),
                'mean': float(n.mean()),
            },
            'missing_frac': float(1.0 - n.mean() / (N_BEAMS * REAL_SLOTS)),
            'frac_in_camera_fov': float(np.median(self.frac_fov)),
            'frac_ground': float(np.mean(self.frac_ground)),
            'elevation_hist': self.elev.tolist(),
            'range_hist': self.range.tolist(),
            'reflectance_hist': {k: v.tolist() for k, v in self.refl.items()},
            'reflectance_mean': {k: v[0] / max(v[1], 1) for k, v in self.refl_sum.items()},
            'reflectance_zero': {k: v[2] / max(v[1], 1) for k, v in self.refl_sum.items()},
        }
        rng_centres = 0.5 * (RANGE_EDGES[1:] + RANGE_EDGES[:-1])
        cum = np.cumsum(self.range) / self.range.sum()
        out['range_median_m'] = float(np.interp(0.5, cum, rng_centres + 0.5))
        if self.per_beam:
            out['points_per_beam'] = np.mean(self.per_beam, axis=0).tolist()
        out['objects'] = objects_summary(self.objects)
        return out


def objects_summary(objects: list[tuple[str, float, int]]) -> dict:
    """Per class: median points per 5 m distance bin, a power-law fit, medians at 10/20/40 m.

    The median at d is over the objects within 2.5 m of d.
    """
    out = {}
    for cls in CLASSES:
        rows = np.array([(d, n) for c, d, n in objects if c == cls], np.float64).reshape(-1, 2)
        at = {}
        for d in AT_DISTANCES:
            sel = np.abs(rows[:, 0] - d) < 2.5
            if sel.any():
                at[str(d)] = {'median': float(np.median(rows[sel, 1])), 'n_obj': int(sel.sum())}
        bins = []
        for lo in np.arange(0.0, 80.0, 5.0):
            sel = (rows[:, 0] >= lo) & (rows[:, 0] < lo + 5)
            if sel.any():
                bins.append(
                    {
                        'd_lo': float(lo),
                        'n_obj': int(sel.sum()),
                        'median': float(np.median(rows[sel, 1])),
                    }
                )
        fit = None
        pos = rows[rows[:, 1] > 0]
        if len(pos) >= 3:
            slope, icpt = np.polyfit(np.log(pos[:, 0] / 10.0), np.log(pos[:, 1]), 1)
            fit = {'a_at_10m': float(math.exp(icpt)), 'b': float(-slope), 'n_used': len(pos)}
        out[cls] = {'n_objects': len(rows), 'distance_bins_5m': bins, 'powerlaw': fit, 'at': at}
    return out


def _at(entry: dict, d: float) -> tuple[float | None, int, float | None]:
    """(median within 2.5 m of d, objects there, power-law value at d) of a class summary."""
    at = entry.get('at', {}).get(str(d))
    fit = entry.get('powerlaw')
    val = None if not fit else fit['a_at_10m'] * (d / 10.0) ** (-fit['b'])
    return (None, 0, val) if at is None else (at['median'], at['n_obj'], val)


def reference_summary(ref: dict) -> dict:
    """The real figures from kitti-real-stats.json in the same shape as Accumulator.summary."""
    rs = ref['summary']
    objs = {}
    for cls in CLASSES:
        entry = ref['objects']['per_class'][cls]['vs_distance_enlarged']
        fit = entry['powerlaw_fit']
        objs[cls] = {
            'n_objects': ref['objects']['per_class'][cls]['n_objects'],
            'distance_bins_5m': entry['distance_bins_5m'],
            'powerlaw': None
            if fit is None
            else {'a_at_10m': fit['a_at_10m'], 'b': fit['b'], 'n_used': fit['n_used']},
        }
    refl = ref['reflectance']
    return {
        'n_scans': len(ref['meta']['frames_full_360']),
        'points_per_scan': rs['n_points_per_full_scan'],
        'missing_frac': rs['missing_frac_overall'],
        'frac_in_camera_fov': rs['frac_in_camera_fov_1242x375_median'],
        'frac_ground': rs['frac_ground_z_lt_m1p5_mean'],
        'elevation_hist': ref['ring_structure']['elevation_histogram_0p1deg']['counts'],
        'range_hist': ref['range']['histogram_1m_0_120']['counts'],
        'range_median_m': rs['range_median_m'],
        'reflectance_hist': {
            'all': refl['all_points_full_scans']['counts'],
            'ground': refl['ground_points_z_lt_m1p5_full_scans']['counts'],
            'car': refl['car_box_points_strict_all_frames']['counts'],
        },
        'reflectance_mean': dict(
            zip(('all', 'ground', 'car'), rs['reflectance_mean_all_ground_car'], strict=True)
        ),
        'reflectance_zero': dict(
            zip(('all', 'ground', 'car'), rs['reflectance_frac_zero_all_ground_car'], strict=True)
        ),
        'points_per_beam': ref['ring_structure']['points_per_beam_per_scan']['mean'],
        'objects': objs,
    }


def compare(sim: dict, real: dict) -> tuple[list[tuple[str, str, str, str, bool | None]], dict]:
    """Rows (figure, simulated, real, measure, target met) and the distances."""
    rows: list[tuple[str, str, str, str, bool | None]] = []
    dist = {}
    sp, rp = sim['points_per_scan']['median'], real['points_per_scan']['median']
    rows.append(
        (
            'points per scan (median)',
            f'{sp:.0f}',
            f'{rp:.0f}',
            f'{100 * (sp / rp - 1):+.1f} %',
            abs(sp / rp - 1) <= 0.10,
        )
    )
    sm, rm = sim['missing_frac'], real['missing_frac']
    rows.append(
        (
            'missing returns',
            f'{100 * sm:.1f} %',
            f'{100 * rm:.1f} %',
            f'{100 * (sm / rm - 1):+.1f} %',
            abs(sm / rm - 1) <= 0.10,
        )
    )
    rows.append(
        (
            'share in camera view',
            f'{100 * sim["frac_in_camera_fov"]:.1f} %',
            f'{100 * real["frac_in_camera_fov"]:.1f} %',
            '',
            None,
        )
    )
    rows.append(
        (
            'share below z = -1.5 m',
            f'{100 * sim["frac_ground"]:.1f} %',
            f'{100 * real["frac_ground"]:.1f} %',
            '',
            None,
        )
    )
    rows.append(
        (
            'range median',
            f'{sim["range_median_m"]:.1f} m',
            f'{real["range_median_m"]:.1f} m',
            '',
            None,
        )
    )
    for name, key, target in (
        ('range histogram', 'range_hist', 0.15),
        ('elevation histogram', 'elevation_hist', None),
    ):
        d = tv_distance(sim[key], real[key])
        dist[key] = d
        rows.append((name, '', '', f'TV {d:.3f}', None if target is None else d < target))
    if 'points_per_beam' in sim:
        d = tv_distance(sim['points_per_beam'], real['points_per_beam'])
        dist['points_per_beam'] = d
        rows.append(('points per beam (shape)', '', '', f'TV {d:.3f}', None))
    for k in ('all', 'ground', 'car'):
        d = tv_distance(sim['reflectance_hist'][k], real['reflectance_hist'][k])
        dist[f'reflectance_{k}'] = d
        sim_k = f'{sim["reflectance_mean"][k]:.3f} / {100 * sim["reflectance_zero"][k]:.0f} %'
        real_k = f'{real["reflectance_mean"][k]:.3f} / {100 * real["reflectance_zero"][k]:.0f} %'
        rows.append((f'reflectance {k}: mean / zeros', sim_k, real_k, f'TV {d:.3f}', d < 0.15))
    # Points in boxes: the real 5 m bins hold 1-4 objects, so the value at d is the power-law
    # fit N = a (d / 10 m)^-b through all objects of a class (least squares in log space on
    # objects with N > 0, as the reference computed it), on both sides; the simulated median
    # within 2.5 m of d is shown beside it.
    for cls in CLASSES:
        for d in AT_DISTANCES:
            s_med, s_n, s_fit = _at(sim['objects'][cls], d)
            _, _, r_fit = _at(real['objects'][cls], d)
            ratio = None if s_fit is None or r_fit is None else s_fit / r_fit
            ok = None if ratio is None else 1 / 1.5 <= ratio <= 1.5
            med = '' if s_med is None else f', median {s_med:.0f} n={s_n}'
            rows.append(
                (
                    f'{cls} points in box at {d:.0f} m',
                    '-' if s_fit is None else f'{s_fit:.0f}{med}',
                    '-' if r_fit is None else f'{r_fit:.0f}',
                    '' if ratio is None else f'x{ratio:.2f}',
                    ok,
                )
            )
    return rows, dist


def plot(sim: dict, real: dict, path: Path) -> None:
    """A PNG of every histogram pair and the points-against-distance curves."""
    import matplotlib

    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    fig, axs = plt.subplots(3, 3, figsize=(16, 13))

    def pair(ax, edges, key_sim, key_real, title, log=False):
        s = np.asarray(key_sim, np.float64)
        r = np.asarray(key_real, np.float64)
        centres = 0.5 * (edges[1:] + edges[:-1])
        ax.step(centres, r / r.sum(), where='mid', label='real', color='k')
        ax.step(centres, s / s.sum(), where='mid', label='simulated', color='tab:red')
        ax.set_title(f'{title} (TV {tv_distance(s, r):.3f})')
        if log:
            ax.set_yscale('log')
        ax.legend()

    beams = np.arange(N_BEAMS + 1) - 0.5
    if 'points_per_beam' in sim:
        pair(axs[0, 0], beams, sim['points_per_beam'], real['points_per_beam'], 'points per beam')
    pair(axs[0, 1], ELEV_EDGES, sim['elevation_hist'], real['elevation_hist'], 'elevation (deg)')
    pair(axs[0, 2], RANGE_EDGES, sim['range_hist'], real['range_hist'], 'range (m)', log=True)
    for ax, k in zip(axs[1], ('all', 'ground', 'car'), strict=True):
        pair(
            ax,
            REFL_EDGES,
            sim['reflectance_hist'][k],
            real['reflectance_hist'][k],
            f'reflectance, {k}',
        )
    for ax, cls in zip(axs[2], CLASSES, strict=True):
        for data, colour, name in ((real, 'k', 'real'), (sim, 'tab:red', 'simulated')):
            entry = data['objects'][cls]
            b = entry['distance_bins_5m']
            ax.plot(
                [x['d_lo'] + 2.5 for x in b],
                [max(x['median'], 0.5) for x in b],
                'o',
                color=colour,
                label=f'{name} bin medians',
            )
            fit = entry.get('powerlaw')
            if fit:
                d = np.linspace(5, 70, 50)
                ax.plot(
                    d,
                    fit['a_at_10m'] * (d / 10) ** -fit['b'],
                    '-',
                    color=colour,
                    label=f'{name} fit a={fit["a_at_10m"]:.0f} b={fit["b"]:.2f}',
                )
        ax.set_yscale('log')
        ax.set_title(f'{cls}: points in box (+0.1 m) vs distance (m)')
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=80)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--frames', type=int, default=30, help='scans for the scan figures')
    parser.add_argument(
        '--object-frames', type=int, default=120, help='frames for the points-in-box figures'
    )
    parser.add_argument(
        '--object-boost',
        type=float,
        default=4.0,
        help='factor on the pedestrian and cyclist shares in the object frames '
        '(cyclists are 4 %% of objects: without it too few to fit)',
    )
    parser.add_argument('--seed', type=int, default=0)
    parser.add_argument('--reference', type=Path, default=DEFAULT_REFERENCE)
    parser.add_argument('--png', type=Path, default=None)
    parser.add_argument('--json', type=Path, default=None)
    parser.add_argument(
        '--real-samples',
        type=Path,
        default=None,
        help='also measure the real frames here (e.g. ../shared/kitti-samples)',
    )
    args = parser.parse_args()
    if not args.reference.is_file():
        print(f'realism: reference {args.reference} not found')
        return 1
    real = reference_summary(json.loads(args.reference.read_text()))
    acc = Accumulator()
    config = SimConfig()
    for i in range(args.frames):
        f = simulate_frame(args.seed, i, config)
        acc.add_scan(f.points, f.calib, f.beam)
        acc.add_objects(f.points, f.labels.objects, f.calib)
    # Objects of more frames, with pedestrians and cyclists boosted; objects only (the scan
    # figures stay those of the default mix), car reflectance from the scan frames only.
    freq = dict(config.scene.class_frequency)
    for cls in ('Pedestrian', 'Cyclist'):
        freq[cls] *= args.object_boost
    boosted = replace(config, scene=replace(config.scene, class_frequency=freq))
    for i in range(args.object_frames):
        f = simulate_frame(args.seed + 1, i, boosted)
        acc.add_objects(f.points, f.labels.objects, f.calib, car_reflectance=False)
    sim = acc.summary()
    rows, dist = compare(sim, real)
    print(
        f'simulated: {args.frames} scans (seed {args.seed}), objects of those and of '
        f'{args.object_frames} more frames (seed {args.seed + 1}, pedestrians and cyclists '
        f'x{args.object_boost:g}); real: {real["n_scans"]} scans and the objects of 12 frames '
        f'(kitti-real-stats)'
    )
    width = max(len(r[0]) for r in rows)
    print(f'{"figure":{width}s}  {"simulated":>28s}  {"real":>22s}  {"measure":>10s}  target')
    for name, s, r, m, ok in rows:
        mark = '' if ok is None else ('met' if ok else 'MISSED')
        print(f'{name:{width}s}  {s:>28s}  {r:>22s}  {m:>10s}  {mark}')
    if args.real_samples is not None:
        check = Accumulator()
        split = kitti.resolve_split_dir(args.real_samples)
        for name in kitti.list_frames(split):
            calib = kitti.read_calib(split / 'calib' / f'{name}.txt')
            pts = kitti.read_velodyne(split / 'velodyne' / f'{name}.bin')
            check.add_scan(pts, calib, None)
            check.add_objects(pts, kitti.read_label(split / 'label_2' / f'{name}.txt'), calib)
        samples = check.summary()
        tv_refl = tv_distance(samples['reflectance_hist']['all'], real['reflectance_hist']['all'])
        tv_range = tv_distance(samples['range_hist'], real['range_hist'])
        print(
            'check, the real sample frames measured here against the reference: TV '
            f'reflectance {tv_refl:.3f}, range {tv_range:.3f}, points per scan '
            f'{samples["points_per_scan"]["median"]:.0f}'
        )
    if args.png is not None:
        plot(sim, real, args.png)
        print(f'wrote {args.png}')
    if args.json is not None:
        args.json.write_text(json.dumps({'simulated': sim, 'tv': dist}, indent=1))
        print(f'wrote {args.json}')
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
