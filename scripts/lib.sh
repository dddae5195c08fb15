# Sourced by reproduce.sh and seeds.sh: one run trained to its end, resumably.

# The last iteration in DIR/metrics.csv (0 before the first).
last_iteration() {
  local last
  last="$(tail -n 1 "$1/metrics.csv" 2>/dev/null | cut -d, -f1)"
  case "$last" in '' | *[!0-9]*) echo 0 ;; *) echo "$last" ;; esac
}

# config_value BIN CONFIG FIELD: the value of a dotted field (`ppo.iterations`)
# of CONFIG as BIN's learner resolves it, the SPEC default where the file sets
# none: scripts read no config themselves.
config_value() {
  "$1/learner" config --config "$2" --get "$3"
}

# keeps_average BIN CONFIG: CONFIG keeps a moving average of the weights
# (`ppo.ema_decay` above 0), which `actor eval` then plays.
keeps_average() {
  awk -v decay="$(config_value "$1" "$2" ppo.ema_decay)" 'BEGIN { exit !(decay + 0 > 0) }'
}

# finished DIR TARGET [CHECKPOINT]: DIR holds a final checkpoint (named
# CHECKPOINT, default final.safetensors) of a run that reached iteration TARGET.
finished() {
  [ -f "$1/${3:-final.safetensors}" ] && [ "$(last_iteration "$1")" = "$2" ]
}

# train_to BIN DIR CONFIG TARGET LOG: trains the run in DIR up to iteration
# TARGET, from its latest checkpoint, or from CONFIG where it has none (an
# empty TARGET: the config's own count). Fails unless the run got there: a
# learner stopped by a signal exits cleanly, with status 0, short of it.
train_to() {
  local bin="$1" dir="$2" config="$3" target="$4" log="$5" stop=()
  [ -n "$target" ] && stop=(--stop-after "$target")
  if [ -f "$dir/checkpoints/latest.safetensors" ]; then
    "$bin/learner" train --run-dir "$dir" --resume "${stop[@]}" --no-progress >> "$log" 2>&1 || return 1
  else
    # A start that died before its first checkpoint left nothing to resume.
    rm -rf "$dir"
    "$bin/learner" train --config "$config" --run-dir "$dir" "${stop[@]}" --no-progress >> "$log" 2>&1 || return 1
  fi
  [ -n "$target" ] || target="$(config_value "$bin" "$dir/config.toml" ppo.iterations)"
  local reached
  reached="$(last_iteration "$dir")"
  if [ "$reached" != "$target" ]; then
    echo "stopped at iteration $reached of $target: run the script again to resume" >> "$log"
    return 1
  fi
}

# set_key FILE TABLE KEY VALUE: `KEY = VALUE` in [TABLE] of the config FILE,
# replacing the key's line where FILE has one, else added under [TABLE] (the
# table appended where FILE has none: a config may list only what it changes).
# KEY must not also be a key of another table.
set_key() {
  local file="$1" table="$2" key="$3" value="$4"
  if grep -q "^$key = " "$file"; then
    sed -i -e "s|^$key = .*|$key = $value|" "$file"
  elif grep -q "^\[$table\]" "$file"; then
    sed -i -e "s|^\[$table\].*|&\n$key = $value|" "$file"
  else
    printf '\n[%s]\n%s = %s\n' "$table" "$key" "$value" >> "$file"
  fi
}

# What a stopped run resumes from (`learner train --resume`). save_unfinished
# keeps it beside the finished runs, so that a later session on another
# machine goes on from a commit of it instead of from iteration 0.
resume_files="config.toml metrics.csv validation.csv checkpoints/latest.safetensors checkpoints/best.safetensors"

# save_unfinished RUN_DIR DEST: RUN_DIR's resumable state copied into DEST,
# replacing what DEST held (nothing where RUN_DIR has no checkpoint yet).
save_unfinished() {
  local from="$1" to="$2" f
  [ -f "$from/checkpoints/latest.safetensors" ] || return 0
  rm -rf "$to.tmp"
  mkdir -p "$to.tmp/checkpoints"
  for f in $resume_files; do
    if [ -f "$from/$f" ]; then cp "$from/$f" "$to.tmp/$f"; fi
  done
  rm -rf "$to"
  mv "$to.tmp" "$to"
}

# restore_unfinished SAVED RUN_DIR: RUN_DIR takes the state save_unfinished
# left in SAVED where that got further than RUN_DIR (which a fresh machine
# does not have at all).
restore_unfinished() {
  local saved="$1" dir="$2"
  [ -f "$saved/checkpoints/latest.safetensors" ] || return 0
  [ "$(last_iteration "$saved")" -gt "$(last_iteration "$dir")" ] || return 0
  rm -rf "$dir"
  mkdir -p "$dir"
  cp -r "$saved/." "$dir/"
}
