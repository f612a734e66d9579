#!/usr/bin/env bash
# The main job on the built-in default model: simulate a small fresh KITTI-format set from a
# seed the model never saw, convert it to a rosbag2 bag, replay the bag through the detector
# exactly as the node runs it, score the replayed bag with the KITTI BEV metric, and draw
# the grid map with its detections (and a real KITTI frame where ../shared/kitti-samples is).
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${DEMO_OUT:-demo_out}
FRAMES=${DEMO_FRAMES:-24}
SEED=${DEMO_SEED:-424242}
T=.venv/bin/topnet
rm -rf "$OUT" && mkdir -p "$OUT"

echo "== simulate $FRAMES frames (seed $SEED) -> $OUT/sim"
$T simulate "$OUT/sim" --frames "$FRAMES" --seed "$SEED" --no-progress
echo "== kitti2bag -> $OUT/sim_bag"
$T kitti2bag "$OUT/sim" "$OUT/sim_bag" --no-progress
echo "== replay through the built-in model -> $OUT/detections_bag"
# AP needs the low-scoring detections too: the replay keeps everything from 0.05 (the node
# publishes from the model's tuned thresholds unless its parameters say otherwise).
cat > "$OUT/replay_params.yaml" <<'YAML'
/**:
  ros__parameters:
    score_threshold: {car: 0.05, pedestrian: 0.05, cyclist: 0.05}
YAML
$T replay "$OUT/sim_bag" "$OUT/detections_bag" --copy-input --no-progress \
  --params "$OUT/replay_params.yaml"
echo "== KITTI BEV evaluation of the replayed bag"
echo "(the devkit steps its recall samples by one object where a class has fewer than 40, as the"
echo " pedestrians and cyclists of a few frames do, which caps their AP; the README's table is"
echo " from 1000 frames)"
$T eval --bag "$OUT/detections_bag" --json "$OUT/eval.json"
echo "== pictures"
$T render "$OUT/sim" --frame 000000 --model default -o "$OUT/sim_000000.png"
SAMPLES=../shared/kitti-samples
if [ -d "$SAMPLES/training/velodyne" ]; then
  for id in 000001 000003 000004; do
    $T render "$SAMPLES" --frame "$id" --model default --image -o "$OUT/kitti_$id.png"
  done
fi
echo "demo outputs in $OUT/: eval.json, detections_bag/, *.png"
