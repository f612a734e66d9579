"""The detector node at sensor rate: KITTI-sized clouds at 10 Hz for a minute.

Starts the `detector` console script (one thread: OMP_NUM_THREADS=1), publishes real-sized
clouds (a KITTI sample scan, ~120k points, 1.9 MB) with reliable QoS at --rate Hz and prints
latency percentiles (publish -> /detections received), clouds dropped, and the node's
resident memory after warm-up and at the end.

    .venv/bin/python bench/bench_node.py [--seconds 60] [--rate 10] [--model PATH]
"""

from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
os.environ.setdefault('ROS_DOMAIN_ID', str(os.getpid() % 90 + 10))

ROOT = Path(__file__).resolve().parent.parent
SAMPLE = ROOT.parent / 'shared' / 'kitti-samples' / 'training' / 'velodyne' / '000001.bin'


def rss_mb(pid: int) -> float:
    for line in Path(f'/proc/{pid}/status').read_text().splitlines():
        if line.startswith('VmRSS:'):
            return int(line.split()[1]) / 1024
    return float('nan')


def cloud_points() -> np.ndarray:
    if SAMPLE.exists():
        return np.fromfile(SAMPLE, np.float32).reshape(-1, 4)
    from topnet_ros.data.simulate import simulate_frame  # a simulated scan where KITTI is absent

    return simulate_frame(seed=0, index=0).points


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--seconds', type=float, default=60.0)
    parser.add_argument('--rate', type=float, default=10.0)
    parser.add_argument('--model', default='', help='model file (default: the built-in one)')
    args = parser.parse_args()

    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import PointCloud2
    from vision_msgs.msg import Detection3DArray

    from msg_adapters.families import RclpyFamily, make_header, stamp_to_ns
    from msg_adapters.pointcloud2 import from_xyzi

    model = args.model
    tmp = None
    if not model:
        from topnet_ros.pipeline import default_model_path

        if not default_model_path().exists():
            sys.path.insert(0, str(ROOT / 'test'))
            from node_fixtures import random_model_file

            tmp = tempfile.TemporaryDirectory()
            model = str(random_model_file(Path(tmp.name) / 'random.pt'))
            print('no built-in model yet: the `default` preset with random weights')
    env = dict(os.environ, OMP_NUM_THREADS='1', OMP_WAIT_POLICY='PASSIVE', PYTHONUNBUFFERED='1')
    cmd = [str(Path(sys.executable).parent / 'detector'), '--ros-args',
           '-p', 'qos_reliability:=reliable']  # fmt: skip
    if model:
        cmd += ['-p', f'model_path:={model}']
    node = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    rclpy.init()
    probe = rclpy.create_node('bench_node_probe')
    reliable = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
    pub = probe.create_publisher(PointCloud2, 'points', reliable)
    sent: dict[int, float] = {}
    latency_ms: list[float] = []
    probe.create_subscription(
        Detection3DArray, 'detections',
        lambda m: latency_ms.append((time.monotonic() - sent[stamp_to_ns(m.header)]) * 1e3)
        if stamp_to_ns(m.header) in sent else None, reliable,
    )  # fmt: skip
    executor = SingleThreadedExecutor()
    executor.add_node(probe)
    family = RclpyFamily()
    points = cloud_points()
    template = from_xyzi(points, make_header(family, 0, 'velo_link'), family)
    # Wait for the node and warm it up (first scans compile kernels).
    deadline = time.monotonic() + 120
    while pub.get_subscription_count() == 0 and time.monotonic() < deadline:
        executor.spin_once(timeout_sec=0.1)
    for k in range(5):
        template.header.stamp.sec, template.header.stamp.nanosec = 1, k
        sent[stamp_to_ns(template.header)] = time.monotonic()
        pub.publish(template)
        end = time.monotonic() + 1.0
        while time.monotonic() < end:
            executor.spin_once(timeout_sec=0.05)
    latency_ms.clear()
    rss_start = rss_mb(node.pid)
    n = int(args.seconds * args.rate)
    period = 1.0 / args.rate
    start = time.monotonic()
    for k in range(n):
        target = start + k * period
        while time.monotonic() < target:
            executor.spin_once(timeout_sec=max(0.0, min(0.01, target - time.monotonic())))
        stamp_ns = 2 * 10**18 + k * round(period * 1e9)
        template.header.stamp.sec, template.header.stamp.nanosec = divmod(stamp_ns, 10**9)
        sent[stamp_ns] = time.monotonic()
        pub.publish(template)
    end = time.monotonic() + 2.0
    while time.monotonic() < end:
        executor.spin_once(timeout_sec=0.05)
    rss_end = rss_mb(node.pid)
    node.send_signal(signal.SIGINT)
    node.wait(timeout=30)
    lat = np.array(latency_ms)
    print(f'node at {args.rate:g} Hz for {args.seconds:g} s, {len(points)}-point clouds '
          f'({len(template.data) / 1e6:.1f} MB), one thread')  # fmt: skip
    print(f'published {n}, detections received {len(lat)}, dropped {n - len(lat)} '
          f'({100 * (n - len(lat)) / n:.1f} %)')  # fmt: skip
    if len(lat):
        p = np.percentile(lat, [50, 90, 99])
        print(f'latency publish -> detections: p50 {p[0]:.1f} ms, p90 {p[1]:.1f} ms, '
              f'p99 {p[2]:.1f} ms, max {lat.max():.1f} ms')  # fmt: skip
    print(f'node memory (RSS): {rss_start:.0f} MB after warm-up, {rss_end:.0f} MB at the end '
          f'({rss_end - rss_start:+.0f} MB)')  # fmt: skip
    executor.shutdown()
    probe.destroy_node()
    rclpy.try_shutdown()
    if tmp is not None:
        tmp.cleanup()


if __name__ == '__main__':
    main()
