#!/usr/bin/env bash
# The main job. Until the learner lands, that is the APF baseline's
# size-transfer evaluation (SPEC section 9) on the given config.
#
#   scripts/launch.sh [--config FILE] [--seed S] [--episodes N]
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
config="$root/configs/paper.toml"
seed=0
episodes=100
while [ $# -gt 0 ]; do
  case "$1" in
    --config) config="$2"; shift 2 ;;
    --seed) seed="$2"; shift 2 ;;
    --episodes) episodes="$2"; shift 2 ;;
    -h|--help) sed -n '2,6p' "$0"; exit 0 ;;
    *) echo "launch.sh: unknown argument '$1' (see --help)" >&2; exit 2 ;;
  esac
done
cargo build --release --quiet --manifest-path "$root/Cargo.toml" -p actor
exec "$root/target/release/actor" --config "$config" eval --policy apf \
  --obstacles 3,5,7,9,11,13 --episodes "$episodes" --seed "$seed"
