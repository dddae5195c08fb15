#!/usr/bin/env bash
# A seed study: trains seeds 0..N-1 of one config, each to the config's own
# iteration count, evaluates every seed's final checkpoint (none picked) on
# scenes no training or validation used, and writes the study's report
# (`learner seeds-report`: every seed, the median, mean and IQM over seeds
# with bootstrap intervals, all seeds' curves). Resumable: run it again and
# it picks up each seed where it stopped, and skips what is done.
#
#   scripts/seeds.sh --config FILE [--seeds N] [--from K] [--out DIR] [--jobs J] [--quick]
#
#   --config FILE  the config every seed trains (its run.seed and model.init_seed set per seed)
#   --seeds N      seeds 0..N-1 (default 10)
#   --from K       only seeds K..N-1 of them (default 0): a study split over
#                  machines or sessions; the report covers every seed in DIR
#   --out DIR      where runs/ and the results go (default: the repository);
#                  results in DIR/results/seeds/<config name>/seed-K/ (config.toml,
#                  metrics.csv, seed-K-final.safetensors, eval-*.json), the
#                  report in DIR/results/seeds/README.md
#   --jobs J       trainings side by side, a core each (default: nproc)
#   --quick        a check of the pipeline: 2 short iterations, 20 episodes
#
# Evaluation: 1,000 episodes at 7 obstacles and 500 at 3, 5, 9, 11 and 13,
# deterministic (eval-mean-*.json) and with sampled actions
# (eval-sample-*.json), evaluation seed 0; where the config keeps a moving
# average of the weights (which those play), the trained weights too
# (eval-trained-mean-*.json). FAM_HGNN_BIN names a folder of
# built binaries (default: a release build of this checkout).
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
. "$root/scripts/lib.sh"

config="" seeds=10 from=0 out="$root" jobs="$(nproc)" quick=0
while [ $# -gt 0 ]; do
  case "$1" in
    --config) config="${2:?--config needs a file}"; shift 2 ;;
    --seeds) seeds="${2:?--seeds needs a number}"; shift 2 ;;
    --from) from="${2:?--from needs a number}"; shift 2 ;;
    --out) out="${2:?--out needs a folder}"; shift 2 ;;
    --jobs) jobs="${2:?--jobs needs a number}"; shift 2 ;;
    --quick) quick=1; shift ;;
    -h|--help) awk 'NR > 1 && /^#/ { sub(/^# ?/, ""); print; next } NR > 1 { exit }' "$0"; exit 0 ;;
    *) echo "seeds.sh: unknown argument '$1' (see --help)" >&2; exit 2 ;;
  esac
done
[ -n "$config" ] || { echo "seeds.sh: --config FILE is required (see --help)" >&2; exit 2; }
[ -f "$config" ] || { echo "seeds.sh: no config file $config" >&2; exit 2; }
for v in "$seeds" "$jobs"; do
  case "$v" in ''|*[!0-9]*|0) echo "seeds.sh: --seeds and --jobs must be positive numbers" >&2; exit 2 ;; esac
done
case "$from" in ''|*[!0-9]*) echo "seeds.sh: --from must be a seed number" >&2; exit 2 ;; esac
[ "$from" -lt "$seeds" ] || { echo "seeds.sh: --from $from leaves no seed below --seeds $seeds" >&2; exit 2; }
config="$(cd "$(dirname "$config")" && pwd)/$(basename "$config")"
name="$(basename "$config" .toml)"
at7=1000 others=500 target=""
if [ "$quick" = 1 ]; then
  at7=20 others=20 target=2
fi
mkdir -p "$out"
out="$(cd "$out" && pwd)"
runs="$out/runs/seeds/$name"
study="$out/results/seeds"
mkdir -p "$runs" "$study/$name"

if [ -z "${FAM_HGNN_BIN:-}" ]; then
  cargo build --release --quiet --manifest-path "$root/Cargo.toml" -p learner -p actor
fi
bin="${FAM_HGNN_BIN:-$root/target/release}"
say() { echo "seeds.sh: $*" >&2; }

# Trains seed K to the end (resuming), then evaluates its final checkpoint.
one_seed() {
  local k="$1" dir="$runs/seed-$1" done_dir="$study/$name/seed-$1" log="$runs/seed-$1.log"
  local cfg="$runs/seed-$k.toml" final="$done_dir/seed-$1-final.safetensors"
  # One gradient thread: seeds train side by side, a core each, and every
  # seed sums its gradients alike.
  cp "$config" "$cfg"
  set_key "$cfg" run seed "$k"
  set_key "$cfg" model init_seed "$k"
  set_key "$cfg" ppo threads 1
  if [ "$quick" = 1 ]; then set_key "$cfg" ppo n_steps 1024; fi
  # (A study written before the checkpoint had its seed in its name.)
  if [ -f "$done_dir/final.safetensors" ] && [ ! -f "$final" ]; then mv "$done_dir/final.safetensors" "$final"; fi
  if [ -f "$done_dir/config.toml" ] && finished "$done_dir" "${target:-$(config_value "$bin" "$done_dir/config.toml" ppo.iterations)}" "$(basename "$final")"; then
    say "$name seed $k: trained before ($done_dir)"
  else
    train_to "$bin" "$dir" "$cfg" "$target" "$log" \
      || { say "training $name seed $k did not finish; see $log"; return 1; }
    mkdir -p "$done_dir"
    cp "$dir/metrics.csv" "$dir/config.toml" "$done_dir/"
    cp "$dir/checkpoints/latest.safetensors" "$final"
    rm -f "$done_dir"/eval-*.json
    say "$name seed $k: trained ($(tail -n 1 "$dir/metrics.csv" | cut -d, -f1) iterations)"
  fi
  # A run that keeps a moving average plays it (eval-*); its trained
  # weights are evaluated too, deterministically (eval-trained-mean-*), to
  # say what the average adds on the same run.
  local evals="mean sample" weights mode part counts episodes file
  keeps_average "$bin" "$done_dir/config.toml" && evals="$evals trained-mean"
  for mode in $evals; do
    weights=evaluated
    [ "$mode" = trained-mean ] && weights=trained
    for part in 7 others; do
      counts=7 episodes=$at7
      [ "$part" = others ] && counts=3,5,9,11,13 episodes=$others
      file="$done_dir/eval-$mode-$part.json"
      grep -q "\"episodes\": $episodes," "$file" 2>/dev/null && continue
      "$bin/actor" eval --policy "$final" --obstacles "$counts" --mode "${mode#trained-}" \
        --weights "$weights" --episodes "$episodes" --seed 0 --json > "$file.tmp" 2>> "$log" \
        || { say "evaluating $name seed $k ($mode) failed; see $log"; return 1; }
      mv "$file.tmp" "$file"
    done
  done
  say "$name seed $k: evaluated ($at7 episodes at 7 obstacles, $others at the others; mean and sample)"
}
export -f one_seed say last_iteration config_value finished train_to set_key keeps_average
export name config runs study bin quick at7 others target

say "$name: seeds $from..$((seeds - 1)), $jobs at a time; runs in $runs"
# Each seed in its own shell (xargs).
seq "$from" $((seeds - 1)) | xargs -P "$jobs" -I{} bash -c 'one_seed "$@"' _ {}

"$bin/learner" seeds-report --dir "$study" --out "$study/README.md"
say "wrote $study/README.md"
