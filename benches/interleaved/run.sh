#!/usr/bin/env bash
# Ours against upstream PyTorch, forward by forward: both models stay loaded in their own
# process (examples/forward_loop.rs, benches/interleaved/upstream_loop.py) and take turns, one
# forward each, ROUNDS times (the order swapped every round), so that a shared host's drift,
# which moves single calls by 10-20 % within minutes, hits both sides alike. Prints every pair
# and their ratio, then the median ratio and the ratio of the two sides' fastest calls.
#
#   benches/interleaved/run.sh dinov2|decoder|dinov2-linears|dinov2-attention [ROUNDS]
#
# UPSTREAM_BENCH_DIR: the folder of a set-up ../shared/tools/upstream-bench (its venv/); run
# with nothing else on the machine.
set -euo pipefail
cd "$(dirname "$0")/../.."
which=${1:?dinov2, decoder, dinov2-linears or dinov2-attention}
rounds=${2:-8}
ub=${UPSTREAM_BENCH_DIR:?the upstream-bench folder, with its venv}
cargo build --release --example forward_loop >&2
fifo=$(mktemp -d)
trap 'rm -rf "$fifo"' EXIT
mkfifo "$fifo"/oi "$fifo"/oo "$fifo"/ui "$fifo"/uo
target/release/examples/forward_loop "$which" <"$fifo"/oi >"$fifo"/oo &
# upstream's import warnings go to a log, shown if it stops early
"$ub/venv/bin/python" benches/interleaved/upstream_loop.py "$ub" "$which" <"$fifo"/ui >"$fifo"/uo \
  2>"$fifo"/upstream.log &
exec {ours_in}>"$fifo"/oi {ours_out}<"$fifo"/oo {up_in}>"$fifo"/ui {up_out}<"$fifo"/uo
# the next line from fd $1 that starts with $2 (the upstream modules print banners on stdout);
# the rest of that line on stdout
line_of() {
  local l
  while read -r l <&"$1"; do
    case "$l" in "$2"*) echo "${l#"$2"}"; return 0 ;; esac
  done
  echo "waiting for '$2': the process ended" >&2
  cat "$fifo"/upstream.log >&2
  return 1
}
line_of "$ours_out" ready >/dev/null
line_of "$up_out" ready >/dev/null
# one untimed warm-up forward each
echo go >&"$ours_in"; line_of "$ours_out" "ours " >/dev/null
echo go >&"$up_in"; line_of "$up_out" "upstream " >/dev/null
one() { # $1 = ours|up: one forward, its seconds on stdout
  if [ "$1" = ours ]; then echo go >&"$ours_in"; line_of "$ours_out" "ours "
  else echo go >&"$up_in"; line_of "$up_out" "upstream "; fi
}
res=()
for r in $(seq 1 "$rounds"); do
  if [ $((r % 2)) -eq 1 ]; then o=$(one ours); u=$(one up); else u=$(one up); o=$(one ours); fi
  echo "round $r: ours $o s, upstream $u s, ratio $(awk -v o="$o" -v u="$u" 'BEGIN{printf "%.3f", o/u}')"
  res+=("$o $u")
done
echo quit >&"$ours_in"; echo quit >&"$up_in"
med=$(printf '%s\n' "${res[@]}" | awk '{printf "%.6f\n", $1/$2}' | sort -g |
  awk '{q[NR]=$1} END{print (NR%2)?q[(NR+1)/2]:(q[NR/2]+q[NR/2+1])/2}')
printf '%s\n' "${res[@]}" | awk -v med="$med" 'NR==1{mo=$1; mu=$2} {if($1<mo)mo=$1; if($2<mu)mu=$2}
  END{printf "median ratio %.3f over %d rounds; fastest ours %.3f s, upstream %.3f s, ratio %.3f\n", med, NR, mo, mu, mo/mu}'
wait
