#!/usr/bin/env bash
# Progress of fuzz campaigns: fuzz/status.sh [TARGET...] (default: all
# under fuzz/out). From AFL's fuzzer_stats, plus the CPU time accrued by
# finished runs (cpu.log) and, for a running one, its processes so far.
here="$(cd "$(dirname "$0")" && pwd)"
targets=("$@")
[ ${#targets[@]} -eq 0 ] && targets=($(ls "$here/out" 2>/dev/null))
printf '%-7s %9s %11s %8s %7s %6s %10s %9s %s\n' target run_time execs exec/s crashes hangs edges coverage "cpu (finished runs + running)"
for t in "${targets[@]}"; do
  stats="$here/out/$t/default/fuzzer_stats"
  [ -f "$stats" ] || continue
  get() { awk -F' *: *' -v k="$1" '$1 == k {print $2}' "$stats"; }
  done_cpu=$(awk '{for (i = 1; i <= NF; i++) if ($i == "user" || $i == "sys") s += $(i + 1)} END {printf "%.0f", s}' "$here/out/$t/cpu.log" 2>/dev/null)
  running=0
  pid=$(get fuzzer_pid)
  if [ -n "$pid" ] && kill -0 "$pid" 2>/dev/null; then
    # afl-fuzz and its forkserver/target children: utime + stime + reaped children's.
    tck=$(getconf CLK_TCK)
    for p in $pid $(pgrep -P "$pid") $(for c in $(pgrep -P "$pid"); do pgrep -P "$c"; done); do
      [ -r /proc/$p/stat ] || continue
      running=$(( running + $(awk '{print $14 + $15 + $16 + $17}' /proc/$p/stat) ))
    done
    running=$(( running / tck ))
  fi
  printf '%-7s %8ss %11s %8s %7s %6s %10s %9s %ss + %ss\n' "$t" "$(get run_time)" "$(get execs_done)" "$(get execs_per_sec)" \
    "$(get saved_crashes)" "$(get saved_hangs)" "$(get edges_found)/$(get total_edges)" "$(get bitmap_cvg)" "${done_cpu:-0}" "$running"
done
