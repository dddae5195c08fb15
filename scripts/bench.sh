#!/usr/bin/env bash
# Measures every stage of the system on this machine and rewrites
# BENCHMARKS.md and its plots (bench/*.png) from the measurements.
#
#   scripts/bench.sh [--quick] [--out FILE]
#
#   --quick     short measurements (about a minute): checks the script, not for quoting
#   --out FILE  the report to write (default BENCHMARKS.md; plots go to bench/ beside it)
#
# Sections: 1 the world (bench-env), 2 transport latency and the learner's
# chunk check (bench-transport; 2b a remote actor's chunk over Zenoh, TLS
# and plain TCP, bench-zenoh),
# 3 collection throughput against actors (bench-collect), 4 the learner
# (bench-update on one thread and on every core, the same step in PyTorch
# beside it, every model's step, and the iteration split of section 5's run), 5 end to end (scripts/launch.sh on configs/paper.toml:
# the whole 300-iteration paper run, a few minutes; one iteration with
# --quick).
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
quick=0
out="$root/BENCHMARKS.md"
while [ $# -gt 0 ]; do
  case "$1" in
    --quick) quick=1; shift ;;
    --out) out="$2"; shift 2 ;;
    -h|--help) awk 'NR > 1 && /^#/ { sub(/^# ?/, ""); print; next } NR > 1 { exit }' "$0"; exit 0 ;;
    *) echo "bench.sh: unknown argument '$1' (see --help)" >&2; exit 2 ;;
  esac
done
case "$out" in /*) ;; *) out="$PWD/$out" ;; esac
plots="$(dirname "$out")/bench"

if [ -z "${FAM_HGNN_BIN:-}" ]; then
  cargo build --release --quiet --manifest-path "$root/Cargo.toml" -p learner -p actor \
    --features learner/zenoh,actor/zenoh
fi
bin="${FAM_HGNN_BIN:-$root/target/release}"
cores="$(nproc)"

if [ "$quick" = 1 ]; then
  mode=quick env_seconds=0.5 env_reps=1 update_reps=1 update_inner=10
  collect_actors="1,2" collect_envs="1,4" collect_steps=512 collect_iters=2 e2e_iters=1 probe_reps=3
else
  mode=full env_seconds=3 env_reps=3 update_reps=3 update_inner=100
  collect_actors="$(seq -s, 1 $((2 * cores)))" collect_envs="1,4,16" collect_steps=2048 collect_iters=3
  e2e_iters=300   # the whole paper run
  probe_reps=100
fi

work="$(mktemp -d "${TMPDIR:-/tmp}/fam-hgnn-bench.XXXXXX")"
trap 'rm -rf "$work"' EXIT
say() { echo "bench.sh: $*" >&2; }
record() { printf '%s\t%s\n' "$1" "$2" >> "$work/commands.tsv"; }
record mode "$mode"
# The host's speed: the same one-thread step before each stage and at the
# end. A shared VM's speed drifts within minutes, so the report shows at
# what speed each section was measured.
probe() {
  printf '{"before": "%s", "step": %s}\n' "$1" \
    "$("$bin/learner" bench-update --threads 1 --reps "$probe_reps" --json)" >> "$work/probes.jsonl"
}
record probe "learner bench-update --threads 1 --reps $probe_reps --json (before each section and at the end)"

probe "1. the world"
say "[1/5] the world, 3, 7 and 13 obstacles ($env_reps x ${env_seconds}s each)"
record env "actor bench-env --obstacles K --seconds $env_seconds --json (K = 3, 7, 13; $env_reps runs each)"
for k in 3 7 13; do
  for ((r = 0; r < env_reps; r++)); do
    "$bin/actor" bench-env --obstacles "$k" --seconds "$env_seconds" --json >> "$work/env.jsonl"
  done
done

probe "2. transport"
say "[2/5] transport latency, iceoryx2 and a Unix socket (10,000 messages each)"
record transport "learner bench-transport --messages 10000 --actors $cores --json"
"$bin/learner" bench-transport --messages 10000 --actors "$cores" --json > "$work/transport.json"
# The same with every process on one core: no cross-core wake-up, so the copy's cost shows.
if command -v taskset > /dev/null; then
  record transport_one_core "taskset -c 0 learner bench-transport --messages 10000 --actors $cores --json"
  taskset -c 0 "$bin/learner" bench-transport --messages 10000 --actors "$cores" --json > "$work/transport-one-core.json"
fi

# A remote actor's chunk over Zenoh, across a veth link into a network
# namespace (root needed; loopback TCP otherwise, and the report says so).
zenoh_messages=2000
[ "$quick" = 1 ] && zenoh_messages=300
record zenoh "learner bench-zenoh --messages $zenoh_messages --stream $zenoh_messages --json"
if ! "$bin/learner" bench-zenoh --messages "$zenoh_messages" --stream "$zenoh_messages" --json > "$work/zenoh.json"; then
  say "no Zenoh measurement (a learner built without --features zenoh?)"; rm -f "$work/zenoh.json"
fi
# The same over TLS with mutual authentication, the README's recipe.
record zenoh_tls "learner bench-zenoh --tls --messages $zenoh_messages --stream $zenoh_messages --json"
if ! "$bin/learner" bench-zenoh --tls --messages "$zenoh_messages" --stream "$zenoh_messages" --json > "$work/zenoh-tls.json"; then
  say "no Zenoh TLS measurement"; rm -f "$work/zenoh-tls.json"
fi

probe "3. collection"
say "[3/5] collection throughput, actors $collect_actors x environments $collect_envs"
record collect "learner bench-collect --actors $collect_actors --envs $collect_envs --steps $collect_steps --iterations $collect_iters --json"
"$bin/learner" bench-collect --actors "$collect_actors" --envs "$collect_envs" --steps "$collect_steps" \
  --iterations "$collect_iters" --json > "$work/collect.json"

# The same step in PyTorch, from PyPI into target/torch-venv once by a full
# run (a few GB with its CUDA libraries, which a CPU run loads but does not
# use), or the Python that TORCH_PYTHON names.
torch_python="${TORCH_PYTHON:-$root/target/torch-venv/bin/python}"
if ! "$torch_python" -c 'import torch' 2> /dev/null; then
  if [ -n "${TORCH_PYTHON:-}" ]; then
    echo "TORCH_PYTHON=$TORCH_PYTHON cannot import torch" > "$work/torch-skipped.txt"
  elif [ "$quick" = 1 ]; then
    echo "a quick run installs no PyTorch; a full run puts it in target/torch-venv" > "$work/torch-skipped.txt"
  elif ! command -v python3 > /dev/null; then
    echo "no python3 on this machine" > "$work/torch-skipped.txt"
  else
    say "installing PyTorch from PyPI into target/torch-venv (once)"
    { python3 -m venv "$root/target/torch-venv" && "$root/target/torch-venv/bin/pip" install --quiet torch numpy; } >&2 ||
      echo "PyTorch could not be installed from PyPI" > "$work/torch-skipped.txt"
  fi
fi
[ -f "$work/torch-skipped.txt" ] && say "the PyTorch step is skipped: $(cat "$work/torch-skipped.txt")"

probe "4. the learner"
say "[4/5] the PPO minibatch step, on one thread and on $cores, ours and PyTorch's ($update_reps interleaved runs each)"
record update "learner bench-update --threads T --reps $update_inner --json (T = 1, $cores; $update_reps interleaved runs)"
record torch "python bench/torch_step.py --threads T --reps $update_inner (T = 1, $cores)"
for ((r = 0; r < update_reps; r++)); do
  for t in 1 "$cores"; do
    if [ "$t" = 1 ]; then
      "$bin/learner" bench-update --threads 1 --reps "$update_inner" --json >> "$work/update.jsonl"
    else
      "$bin/learner" bench-update --threads "$t" --reps "$update_inner" --json >> "$work/update-threads.jsonl"
    fi
    if [ ! -f "$work/torch-skipped.txt" ]; then
      "$torch_python" "$root/bench/torch_step.py" --threads "$t" --reps "$update_inner" >> "$work/torch.jsonl"
    fi
  done
done
probe "4. every model's step"
# Every model's step, the paper's baselines beside FAM-HGNN, runs interleaved.
models="fam-hgnn hgnn rgcn fam-rgcn gcn fam-gcn gat mlp"
record update_models "learner bench-update --model M --threads 1 --reps $update_inner --json (M = ${models// /, }; $update_reps interleaved runs)"
for ((r = 0; r < update_reps; r++)); do
  for m in $models; do
    "$bin/learner" bench-update --model "$m" --threads 1 --reps "$update_inner" --json >> "$work/update-models.jsonl"
  done
done

probe "5. end to end"
say "[5/5] end to end: scripts/launch.sh, configs/paper.toml, $e2e_iters iterations, $cores actors"
record e2e "scripts/launch.sh --config configs/paper.toml --actors $cores --stop-after $e2e_iters"
start="$(date +%s.%N)"
FAM_HGNN_BIN="$bin" "$root/scripts/launch.sh" --config "$root/configs/paper.toml" --actors "$cores" \
  --run-dir "$work/e2e" --stop-after "$e2e_iters" > "$work/e2e.log" 2>&1 || {
  say "the end-to-end run failed; its log:"; cat "$work/e2e.log" >&2; exit 1; }
end="$(date +%s.%N)"
awk -v a="$start" -v b="$end" -v n="$cores" -v k="$e2e_iters" \
  'BEGIN { printf "{\"seconds\": %.3f, \"actors\": %d, \"iterations\": %d}\n", b - a, n, k }' > "$work/e2e.json"

probe "the end"

"$bin/learner" bench-report --dir "$work" --out "$out" --plots "$plots" --notes "$root/bench/tried.md" \
  --in-process "$root/results/experiments"
say "wrote $out and $plots/"
