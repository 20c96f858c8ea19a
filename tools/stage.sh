#!/bin/bash
# Sourced by the prepared GPU runs (tools/gpu_training.sh, tools/gpu_int8.sh): `stage NAME COMMAND...` runs the
# command with its output in $OUT/NAME.log, appends "HH:MM:SS NAME rc=RC SECONDS s" to $OUT/times.txt, and keeps the
# first failure's exit status in $status (the caller sets OUT and status=0 first).
stage() {
  local name=$1 t0=$SECONDS rc
  shift
  "$@" > "$OUT/$name.log" 2>&1
  rc=$?
  echo "$(date +%T) $name rc=$rc $((SECONDS - t0)) s" | tee -a "$OUT/times.txt"
  [ $rc -eq 0 ] || { [ "$status" -ne 0 ] || status=$rc; }
  return $rc
}
