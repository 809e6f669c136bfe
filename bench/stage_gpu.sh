#!/usr/bin/env bash
# Stage the Python packages the GPU benchmarks need (Taichi, Warp, trimesh, shapely, spconv 2.3.8
# for the peer) for the GPU machine, whose Python 3.12 has torch but reaches no package index. The
# wheels are unpacked into one site folder, packed as one xz tarball (~178 MB instead of ~300 MB
# of wheels) and split into bundles that each fit one device call with the working tree (64 MiB in
# all): four calls at today's tree size (the ~300 MB of plain wheels take at least seven of
# ../shared/device/stage-wheels' 45 MiB bundles).
#
# usage (from the repository root):   bash bench/stage_gpu.sh
# then, while the machine is warm, one call per bundle in order, carrying only that bundle:
#   bash .device/s1/unpack.sh        ...        bash .device/sN/unpack.sh && <command>
# The last call unpacks everything into /tmp/site; that call and later ones start with
#   export PYTHONPATH=/tmp/site:$PWD WARP_CACHE_PATH=/tmp/warpcache
set -euo pipefail
[ $# -eq 0 ] || { sed -n 2,13p "$0"; exit 2; }
cd "$(git rev-parse --show-toplevel)"
grep -qx '/.device/' .git/info/exclude 2>/dev/null || echo '/.device/' >> .git/info/exclude
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
python3 -m pip download -q --no-deps --only-binary=:all: --python-version 3.12 --implementation cp \
  --platform manylinux_2_28_x86_64 --platform manylinux_2_27_x86_64 --platform manylinux_2_17_x86_64 \
  --platform manylinux2014_x86_64 --platform any -d "$work/wheels" \
  taichi==1.7.4 warp-lang==1.19.0 dill colorama trimesh shapely \
  spconv-cu126==2.3.8 "cumm-cu126<0.8" pccm ccimport pybind11 fire lark portalocker termcolor
mkdir "$work/site"
for w in "$work"/wheels/*.whl; do unzip -q -o "$w" -d "$work/site"; done
rm -rf "$work"/site/warp/tests "$work"/site/warp/examples "$work"/site/taichi/examples  # not imported
echo "packing $(du -sh "$work/site" | cut -f1) of packages (xz, a few minutes)"
tar -C "$work/site" -cf - . | xz -9 -T0 > "$work/site.tar.xz"
# each bundle gets what a call has left after the working tree (tracked and untracked files), less 1 MiB
tree=$(git ls-files -co --exclude-standard -z | xargs -0 du -cb 2>/dev/null | tail -1 | cut -f1)
room=$(( 64 * 1024 * 1024 - tree - 1024 * 1024 ))
[ "$room" -gt 0 ] || { echo "the working tree ($tree bytes) leaves no room in a 64 MiB device call" >&2; exit 1; }
total=$(stat -c %s "$work/site.tar.xz")
n=$(( (total + room - 1) / room ))
rm -rf .device/s[0-9]*
split -n "$n" -d -a 3 "$work/site.tar.xz" "$work/part."
for i in $(seq 1 "$n"); do
  mkdir -p ".device/s$i"
  mv "$work/$(printf 'part.%03d' $((i - 1)))" ".device/s$i/"
  cat > ".device/s$i/unpack.sh" <<EOS
set -e; mkdir -p /tmp/parts; cp "\$(dirname "\$0")"/part.* /tmp/parts/
if [ $i -eq $n ]; then
  mkdir -p /tmp/site; cat /tmp/parts/part.* | python3 -c "import sys, tarfile
tarfile.open(fileobj=sys.stdin.buffer, mode='r|xz').extractall('/tmp/site', filter='fully_trusted')"
  rm -rf /tmp/parts
  echo "unpacked into /tmp/site: \$(ls /tmp/site | grep -v -c dist-info) packages"
fi
EOS
done
echo "staged $n bundles; carry each in its own call, in order:"
for i in $(seq 1 "$n"); do echo "  .device/s$i ($(du -sh ".device/s$i" | cut -f1))  ->  bash .device/s$i/unpack.sh"; done
