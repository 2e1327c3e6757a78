#!/usr/bin/env bash
# Headless screenshot of a rerun recording, as a user would see it in the viewer.
#
#   benchmarks/screenshot.sh RUN.rrd OUT.png [WIDTHxHEIGHT]
#
# Needs a Vulkan software driver once: apt-get install -y mesa-vulkan-drivers libvulkan1.
# About one run in four captures before the data is loaded, so a capture smaller than a
# loaded one (or a failure) is retried once. The viewer's start-up notifications may show
# in the top-right corner.
set -euo pipefail
if [[ $# -lt 2 ]]; then
  echo "usage: $0 RUN.rrd OUT.png [WIDTHxHEIGHT]" >&2
  exit 2
fi
rrd=$1
out=$2
size=${3:-1400x800}
rerun_bin=${RERUN:-$(dirname "$(command -v python || echo /work/venv/bin/python)")/rerun}
[[ -x $rerun_bin ]] || rerun_bin=/work/venv/bin/rerun
[[ -x $rerun_bin ]] || rerun_bin=rerun
[[ -f $rrd ]] || { echo "no such recording: $rrd" >&2; exit 2; }

shoot() {
  timeout 180 "$rerun_bin" --headless --renderer vulkan --window-size "$size" --screenshot-to "$1" "$rrd" >/dev/null 2>&1
}

tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
shoot "$tmp/a.png" || true
shoot "$tmp/b.png" || true
best=""
for f in "$tmp/a.png" "$tmp/b.png"; do
  [[ -s $f ]] || continue
  # a capture taken before the data loaded is nearly empty, so it compresses smaller
  if [[ -z $best ]] || (( $(stat -c %s "$f") > $(stat -c %s "$best") )); then best=$f; fi
done
[[ -n $best ]] || { echo "screenshot failed twice for $rrd" >&2; exit 1; }
mkdir -p "$(dirname "$out")"
cp "$best" "$out"
echo "$out"
