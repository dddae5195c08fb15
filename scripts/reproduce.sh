#!/usr/bin/env bash
# Reruns the paper's experiments: trains every model (the paper's config,
# K seeds, one budget for all), evaluates each trained model's size transfer
# (3-13 obstacles, fixed evaluation seeds) beside APF, runs the readout and
# embedding-size studies and the mixed-size training, and writes RESULTS.md
# with its plots. Rerun it to resume: finished runs and evaluations are kept.
# Each finished run leaves results/experiments/<name>/ with its config,
# metrics.csv, final checkpoint (final.safetensors) and evaluations
# (transfer.json with the deterministic policy, transfer-sample.json with
# sampled actions, as `actor eval --json` prints them; 500 episodes an
# obstacle count, on the same scenes as APF's apf.json), and recheck.json and
# recheck-sample.json (the 7-obstacle rows again on other scenes, evaluation
# seed 1): what is committed. A run stopped short (a signal, a session's end)
# leaves its resumable state in results/experiments/<name>/unfinished/:
# committed too, it lets the next session on another machine go on from there.
#
# Another recipe (--config, for instance configs/reliable.toml) trains the
# same models into results/experiments-<its name>/ and runs no studies (they
# are the paper config's); RESULTS.md shows its runs as a table of their own.
#
#   scripts/reproduce.sh [--quick] [--seeds K] [--models LIST] [--out DIR]
#                        [--config FILE] [--budget ITERATIONS] [--jobs J]
#                        [--study-seeds K] [--no-studies]
#
#   --quick          a short check (1 seed, 2 short iterations unless --budget, 10 episodes), minutes
#   --seeds K        seeds per model (default 2)
#   --models LIST    comma-separated models (default: all eight; see configs/paper.toml)
#   --out DIR        where RESULTS.md, results/ and runs/ go (default: the repository)
#   --config FILE    the recipe every run starts from (default configs/paper.toml)
#   --budget N       iterations per run (default: the config's, 300 for the paper's; the same for every run)
#   --jobs J         trainings in parallel (default: nproc)
#   --study-seeds K  seeds of each readout, head-size and mixed-size run (default 3)
#   --no-studies     only the models: no readout / embedding studies, no mixed-size training
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
. "$root/scripts/lib.sh"
quick=0
seeds=2
models="fam-hgnn,hgnn,rgcn,fam-rgcn,gcn,fam-gcn,gat,mlp"
out="$root"
budget=
jobs="$(nproc)"
recipe="$root/configs/paper.toml"
studies=1
study_seeds=3
while [ $# -gt 0 ]; do
  case "$1" in
    --quick) quick=1; shift ;;
    --seeds) seeds="$2"; shift 2 ;;
    --models) models="$2"; shift 2 ;;
    --out) out="$2"; shift 2 ;;
    --config) recipe="$2"; shift 2 ;;
    --budget) budget="$2"; shift 2 ;;
    --jobs) jobs="$2"; shift 2 ;;
    --study-seeds) study_seeds="$2"; shift 2 ;;
    --no-studies) studies=0; shift ;;
    -h|--help) awk 'NR > 1 && /^#/ { sub(/^# ?/, ""); print; next } NR > 1 { exit }' "$0"; exit 0 ;;
    *) echo "reproduce.sh: unknown argument '$1' (see --help)" >&2; exit 2 ;;
  esac
done
[ -f "$recipe" ] || { echo "reproduce.sh: --config $recipe: no such file" >&2; exit 2; }
recipe="$(cd "$(dirname "$recipe")" && pwd)/$(basename "$recipe")"
# The paper's config trains into results/experiments/, another into a folder
# named after it, without the studies.
recipe_name=
if [ "$recipe" != "$(cd "$root/configs" && pwd)/paper.toml" ]; then
  recipe_name="$(basename "$recipe" .toml)"
  case "$recipe_name" in ''|*[!A-Za-z0-9_-]*) echo "reproduce.sh: --config $recipe: name the file with letters, digits, '-' and '_'" >&2; exit 2 ;; esac
  studies=0
fi
if [ -z "${FAM_HGNN_BIN:-}" ]; then
  cargo build --release --quiet --manifest-path "$root/Cargo.toml" -p learner -p actor
fi
bin="${FAM_HGNN_BIN:-$root/target/release}"
# The recipe's own iterations (its file's or the SPEC default, as the learner
# resolves them; a config it rejects stops here), or two short ones for
# --quick, unless --budget says.
if [ -z "$budget" ]; then
  if [ "$quick" = 1 ]; then
    budget=2
  else
    budget="$(config_value "$bin" "$recipe" ppo.iterations)"
  fi
fi
for v in "$seeds" "$budget" "$jobs" "$study_seeds"; do
  case "$v" in ''|*[!0-9]*|0) echo "reproduce.sh: --seeds, --budget, --jobs and --study-seeds must be positive numbers" >&2; exit 2 ;; esac
done
episodes=500
if [ "$quick" = 1 ]; then
  seeds=1 study_seeds=1 episodes=10
fi
mkdir -p "$out"
out="$(cd "$out" && pwd)"
runs="$out/runs/reproduce"
exp="$out/results/experiments${recipe_name:+-$recipe_name}"
[ -z "$recipe_name" ] || runs="$runs-$recipe_name"
mkdir -p "$runs" "$exp"

say() { echo "reproduce.sh: $*" >&2; }
# The commit whose binaries train: a COMMIT file beside FAM_HGNN_BIN's
# binaries, or this checkout when the script built them.
if [ -n "${FAM_HGNN_BIN:-}" ]; then
  trained_by="$(cat "$bin/COMMIT" 2>/dev/null || echo unknown)"
else
  trained_by="$(git -C "$root" rev-parse --short HEAD 2>/dev/null || echo unknown)"
  [ -z "$(git -C "$root" status --porcelain --untracked-files=no 2>/dev/null)" ] || trained_by="$trained_by-dirty"
fi

# A run's config: the recipe (configs/paper.toml) with the lines of one experiment changed,
# and one gradient thread (--jobs runs trainings side by side, a core each;
# every run of the study sums its gradient the same way).
#   config NAME MODEL SEED [READOUT] [HEADS] [MIXED]
config() {
  local name="$1" model="$2" seed="$3" readout="${4:-eq19}" heads="${5:-[64]}" mixed="${6:-[]}"
  local path="$runs/$name.toml"
  cp "$recipe" "$path"
  set_key "$path" model kind "\"$model\""
  set_key "$path" model readout "\"$readout\""
  set_key "$path" model head_sizes "$heads"
  set_key "$path" model init_seed "$seed"
  set_key "$path" run seed "$seed"
  set_key "$path" ppo threads 1
  if [ "$mixed" != "[]" ]; then set_key "$path" world mixed_obstacles "$mixed"; fi
  # The MLP baseline reads one obstacle count: it trains at the config's own
  # count where a recipe mixes them.
  if [ "$model" = mlp ] && grep -q '^mixed_obstacles = ' "$path"; then set_key "$path" world mixed_obstacles "[]"; fi
  if [ "$quick" = 1 ]; then set_key "$path" ppo n_steps 1024; fi
  printf '{"name": "%s", "model": "%s", "seed": %s, "readout": "%s", "head_sizes": %s, "mixed_obstacles": %s, "budget": %s, "episodes": %s, "quick": %s, "trained_by": "%s", "recipe": "%s"}\n' \
    "$name" "$model" "$seed" "$readout" "$heads" "$mixed" "$budget" "$episodes" "$quick" "$trained_by" "${recipe_name:-paper}" > "$runs/$name.json"
  echo "$name"
}

# Every experiment, one name per line.
experiments() {
  local s
  for ((s = 0; s < seeds; s++)); do
    for m in ${models//,/ }; do config "$m-s$s" "$m" "$s"; done
  done
  [ "$studies" = 1 ] || return 0
  # The sensitivity studies and the mixed-size training (FAM-HGNN), seed by
  # seed, so that an interrupted study has whole seeds of every variant.
  for ((s = 0; s < study_seeds; s++)); do
    for r in robot-target mean max min; do config "fam-hgnn-readout-$r-s$s" fam-hgnn "$s" "$r"; done
    for h in "[32]" "[128]" "[64, 64]"; do
      local tag="${h//[\[\] ]/}"
      config "fam-hgnn-heads-${tag//,/x}-s$s" fam-hgnn "$s" eq19 "$h"
    done
    config "fam-hgnn-mixed-s$s" fam-hgnn "$s" eq19 "[64]" "[3, 13]"
  done
}

# Trains one experiment up to the budget (resuming), then evaluates its final
# checkpoint in both action modes.
run_one() {
  local name="$1" dir="$runs/$1" done_dir="$exp/$1"
  local log="$runs/$name.log"
  # A run committed at this budget (its final checkpoint) is trained.
  if finished "$done_dir" "$budget" && grep -q "\"budget\": $budget," "$done_dir/info.json" 2>/dev/null; then
    say "$name: trained before ($budget iterations, $done_dir)"
  else
    # A run stopped in an earlier session goes on from the state it left.
    restore_unfinished "$done_dir/unfinished" "$dir"
    if ! train_to "$bin" "$dir" "$runs/$name.toml" "$budget" "$log"; then
      save_unfinished "$dir" "$done_dir/unfinished"
      say "training $name did not finish (iteration $(last_iteration "$dir") of $budget; see $log);" \
        "a rerun resumes it, here or from a commit of $done_dir/unfinished"
      return 1
    fi
    mkdir -p "$done_dir"
    cp "$dir/metrics.csv" "$done_dir/metrics.csv"
    cp "$dir/config.toml" "$done_dir/config.toml"
    cp "$dir/checkpoints/latest.safetensors" "$done_dir/final.safetensors"
    cp "$runs/$name.json" "$done_dir/info.json"
    rm -f "$done_dir"/transfer*.json "$done_dir"/recheck*.json
    rm -rf "$done_dir/unfinished"
    say "$name: trained ($(tail -n 1 "$dir/metrics.csv" | cut -d, -f1) iterations)"
  fi
  local counts="3,5,7,9,11,13"
  grep -q '"model": "mlp"' "$done_dir/info.json" && counts="7"
  # transfer.json: the deterministic policy at every count; transfer-sample.json:
  # sampled actions. recheck.json, recheck-sample.json: the 7-obstacle rows
  # again on other scenes (evaluation seed 1).
  local what prefix obstacles seed mode file
  for what in "transfer $counts 0" "recheck 7 1"; do
    read -r prefix obstacles seed <<< "$what"
    for mode in mean sample; do
      file="$done_dir/$prefix.json"
      [ "$mode" = sample ] && file="$done_dir/$prefix-sample.json"
      # An evaluation of another episode count is redone.
      grep -q "\"episodes\": $episodes," "$file" 2>/dev/null && continue
      "$bin/actor" eval --policy "$done_dir/final.safetensors" --obstacles "$obstacles" --mode "$mode" \
        --seed "$seed" --episodes "$episodes" --json > "$file.tmp" 2>> "$log" \
        || { say "evaluating $name ($prefix, $mode) failed; see $log"; return 1; }
      mv "$file.tmp" "$file"
    done
  done
  say "$name: evaluated ($episodes episodes a count, mean and sample; rechecked at 7 on other scenes)"
}
export -f run_one say last_iteration config_value finished train_to save_unfinished restore_unfinished
export runs exp bin budget episodes resume_files

names="$(experiments)"
total="$(echo "$names" | wc -l)"
say "$total runs, budget $budget iterations each, $jobs at a time; runs in $runs"
echo "$names" | xargs -P "$jobs" -I{} bash -c 'run_one "$@"' _ {}

# The machine the runs train on, named in RESULTS.md.
[ -f "$exp/machine.txt" ] || echo "$(nproc) cores of an $(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2 | sed 's/^ //')" > "$exp/machine.txt"

say "APF, the learning-free baseline"
if ! grep -q "\"episodes\": $episodes," "$exp/apf.json" 2>/dev/null; then
  "$bin/actor" eval --policy apf --obstacles 3,5,7,9,11,13 --episodes "$episodes" --json > "$exp/apf.json.tmp.$$"
  mv "$exp/apf.json.tmp.$$" "$exp/apf.json"
fi

# RESULTS.md: the paper config's runs, and each other recipe's as a table of
# its own: a folder results/experiments-NAME whose runs say they were trained
# from NAME (not, say, results/experiments-10it, an earlier budget's).
recipes=()
for d in "$out"/results/experiments-*/; do
  d="${d%/}" name="${d##*/experiments-}"
  if grep -qs "\"recipe\": \"$name\"" "$d"/*/info.json; then recipes+=(--recipe-dir "$d"); fi
done
if ! compgen -G "$out/results/experiments/*/info.json" > /dev/null; then
  say "no run of configs/paper.toml in $out/results/experiments, which RESULTS.md is built on: not written" \
    "(the runs of $(basename "$recipe") are in $exp)"
  exit 0
fi
"$bin/learner" results --dir "$out/results/experiments" "${recipes[@]}" --out "$out/RESULTS.md" --plots "$out/results/plots"
say "wrote $out/RESULTS.md"
