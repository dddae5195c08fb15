#!/usr/bin/env bash
# Trains FAM-HGNN on this machine: one learner and N actor processes that
# exchange trajectories and weights over iceoryx2 shared memory.
#
#   scripts/launch.sh [--config FILE] [--actors N] [--run-dir DIR] [--resume]
#                     [--no-restart] [--stop-after K]
#                     [--listen tls/ADDR:PORT --tls DIR [--remote-actors R]]
#
#   --config FILE        run config (default configs/paper.toml: the paper's training)
#   --actors N           local actor processes (default: one per core, nproc)
#   --run-dir DIR        run directory (default runs/<config>-<date>); with --resume, required
#   --resume             continue the run in --run-dir from its latest checkpoint
#   --no-restart         leave a crashed actor dead (its environments drop out)
#   --stop-after K       stop after iteration K (a budget; --resume continues)
#   --listen ENDPOINT    also take R actors from other hosts over Zenoh
#                        (scripts/launch-actors.sh --connect ENDPOINT there);
#                        builds with --features zenoh; --actors may be 0
#   --tls DIR            with a tls/ endpoint: the run's certificates
#                        (learner certs init --dir DIR --host ADDR); only hosts
#                        with a certificate signed by its CA can join
#   --insecure           allow a plain tcp/ endpoint: anyone who reaches the
#                        port can join, read the weights and send chunks
#   --remote-actors R    remote actor slots (default 1)
#
# On a terminal the learner shows a progress bar (iterations, transitions/s,
# return, success, ETA); otherwise one log line per iteration. Ctrl-C stops
# every process cleanly after a checkpoint of the last complete iteration.
# The exit status is the learner's (130 after Ctrl-C).
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
config="$root/configs/paper.toml"
actors="$(nproc)"
run_dir=""
resume=0
restart=1
listen=""
remote=1
link_args=()
extra=()
while [ $# -gt 0 ]; do
  case "$1" in
    --config) config="$2"; shift 2 ;;
    --actors) actors="$2"; shift 2 ;;
    --run-dir) run_dir="$2"; shift 2 ;;
    --resume) resume=1; shift ;;
    --no-restart) restart=0; shift ;;
    --stop-after) extra+=(--stop-after "$2"); shift 2 ;;
    --listen) listen="$2"; shift 2 ;;
    --tls) link_args+=(--tls "$2"); shift 2 ;;
    --insecure) link_args+=(--insecure); shift ;;
    --remote-actors) remote="$2"; shift 2 ;;
    -h|--help) awk 'NR > 1 && /^#/ { sub(/^# ?/, ""); print; next } NR > 1 { exit }' "$0"; exit 0 ;;
    *) echo "launch.sh: unknown argument '$1' (see --help)" >&2; exit 2 ;;
  esac
done
case "$actors" in ''|*[!0-9]*) echo "launch.sh: --actors must be a number" >&2; exit 2 ;; esac
case "$remote" in ''|*[!0-9]*|0) echo "launch.sh: --remote-actors must be a positive number" >&2; exit 2 ;; esac
if [ -z "$listen" ] && [ "$actors" = 0 ]; then
  echo "launch.sh: --actors 0 needs --listen (remote actors)" >&2; exit 2
fi
# Actor ids: 0..actors are local, the remote slots follow.
total="$actors"
remote_args=()
features=()
if [ -n "$listen" ]; then
  total=$((actors + remote))
  remote_args=(--listen "$listen" --remote-actors "$remote" "${link_args[@]}")
  features=(--features learner/zenoh,actor/zenoh)
fi

# FAM_HGNN_BIN names a folder of already built binaries (the tests use it).
if [ -z "${FAM_HGNN_BIN:-}" ]; then
  cargo build --release --quiet --manifest-path "$root/Cargo.toml" -p learner -p actor "${features[@]}"
fi
bin="${FAM_HGNN_BIN:-$root/target/release}"

if [ "$resume" = 1 ]; then
  [ -n "$run_dir" ] || { echo "launch.sh: --resume needs --run-dir" >&2; exit 2; }
  config="$run_dir/config.toml"
  learner_args=(--run-dir "$run_dir" --resume)
else
  if [ -z "$run_dir" ]; then
    run_dir="runs/$(basename "$config" .toml)-$(date +%Y%m%d-%H%M%S)"
  fi
  learner_args=(--config "$config" --run-dir "$run_dir")
fi
# One run id per launch: every service and node of the run lives under it.
run_id="launch-$$-$(date +%s)"
echo "launch.sh: run directory $run_dir (run id $run_id, $actors local actors${listen:+, $remote remote via $listen})"

pids=()
stopping=0
stop_all() {
  stopping=1
  for p in "${pids[@]}"; do kill -TERM "$p" 2>/dev/null || true; done
}
# A hang-up (the terminal closed) stops the run as Ctrl-C does.
trap stop_all INT TERM HUP

# A progress bar on a terminal; the log lines otherwise.
progress=(--no-progress)
[ -t 2 ] && progress=()
"$bin/learner" train "${learner_args[@]}" --transport shm --run-id "$run_id" --actors "$actors" \
  "${remote_args[@]}" "${progress[@]}" "${extra[@]}" &
learner=$!
pids+=("$learner")

# Each actor runs in a loop that restarts it after a crash, while the learner lives.
for ((k = 0; k < actors; k++)); do
  (
    trap 'kill -TERM "$child" 2>/dev/null; wait "$child"; exit 0' TERM INT HUP
    while :; do
      "$bin/actor" --config "$config" run --run "$run_id" --actor-id "$k" --actors "$total" &
      child=$!
      status=0
      wait "$child" || status=$?
      if [ "$status" = 0 ] || [ "$restart" = 0 ] || ! kill -0 "$learner" 2>/dev/null; then
        exit "$status"
      fi
      echo "launch.sh: actor $k exited with status $status; restarting it" >&2
      sleep 0.5
    done
  ) &
  pids+=("$!")
done

# A trapped signal interrupts `wait` (status 128 + signal) while the learner
# still checkpoints: wait again until it has exited.
while :; do
  status=0
  wait "$learner" || status=$?
  kill -0 "$learner" 2>/dev/null || break
done
if [ "$stopping" = 1 ] && [ "$status" = 0 ]; then status=130; fi
# The actors leave on the learner's finish signal, or on noticing it is gone.
for p in "${pids[@]:1}"; do
  for _ in $(seq 50); do kill -0 "$p" 2>/dev/null || break; sleep 0.1; done
  kill -TERM "$p" 2>/dev/null || true
  wait "$p" 2>/dev/null || true
done
"$bin/actor" cleanup --run "$run_id" >/dev/null 2>&1 || true
echo "launch.sh: learner exited with status $status; run directory $run_dir"
exit "$status"
