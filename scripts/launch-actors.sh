#!/usr/bin/env bash
# Starts actor processes on this host for a learner on another one, over
# Zenoh. The learner hands each actor its slot, the run id and the run's
# config, so this host needs the same build of the sources, not the same files.
#
#   scripts/launch-actors.sh --connect tls/ADDR:PORT --tls DIR [--actors N]
#                            [--no-restart] [--learner-timeout S]
#
#   --connect ENDPOINT    the learner's --listen endpoint (scripts/launch.sh --listen)
#   --tls DIR             this host's certificates: actor-key.pem and actor.csr
#                         from `actor certs request --dir DIR --name HOST`, and
#                         from the learner's host the signed actor.pem and ca.pem
#   --insecure            connect to a plain tcp/ endpoint
#   --actors N            actor processes (default: one per core, nproc)
#   --no-restart          leave an actor that failed dead
#   --learner-timeout S   seconds an actor keeps trying to join, or waits for a
#                         learner gone silent, before it exits (default 60)
#
# An actor that exits with an error (its learner silent too long, a crash) is
# started again, so a standing host joins the next run by itself; actors exit
# for good when their learner finishes the run. Ctrl-C stops them all.
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
connect=""
actors="$(nproc)"
restart=1
timeout=60
link_args=()
while [ $# -gt 0 ]; do
  case "$1" in
    --connect) connect="$2"; shift 2 ;;
    --tls) link_args+=(--tls "$2"); shift 2 ;;
    --insecure) link_args+=(--insecure); shift ;;
    --actors) actors="$2"; shift 2 ;;
    --no-restart) restart=0; shift ;;
    --learner-timeout) timeout="$2"; shift 2 ;;
    -h|--help) awk 'NR > 1 && /^#/ { sub(/^# ?/, ""); print; next } NR > 1 { exit }' "$0"; exit 0 ;;
    *) echo "launch-actors.sh: unknown argument '$1' (see --help)" >&2; exit 2 ;;
  esac
done
[ -n "$connect" ] || { echo "launch-actors.sh: --connect tls/ADDR:PORT is required" >&2; exit 2; }
case "$actors" in ''|*[!0-9]*|0) echo "launch-actors.sh: --actors must be a positive number" >&2; exit 2 ;; esac

# FAM_HGNN_BIN names a folder of already built binaries (the tests use it).
if [ -z "${FAM_HGNN_BIN:-}" ]; then
  cargo build --release --quiet --manifest-path "$root/Cargo.toml" -p actor --features actor/zenoh
fi
bin="${FAM_HGNN_BIN:-$root/target/release}"
echo "launch-actors.sh: $actors actors for the learner at $connect"

pids=()
stop_all() {
  for p in "${pids[@]}"; do kill -TERM "$p" 2>/dev/null || true; done
}
trap stop_all INT TERM HUP

for ((k = 0; k < actors; k++)); do
  (
    trap 'kill -TERM "$child" 2>/dev/null; wait "$child"; exit 0' TERM INT HUP
    while :; do
      "$bin/actor" connect --connect "$connect" "${link_args[@]}" --learner-timeout "$timeout" &
      child=$!
      status=0
      wait "$child" || status=$?
      if [ "$status" = 0 ] || [ "$restart" = 0 ]; then
        exit "$status"
      fi
      echo "launch-actors.sh: actor $k exited with status $status; starting it again" >&2
      sleep 1
    done
  ) &
  pids+=("$!")
done

status=0
for p in "${pids[@]}"; do
  wait "$p" || status=$?
done
echo "launch-actors.sh: every actor has exited"
exit "$status"
