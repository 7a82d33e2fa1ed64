#!/usr/bin/env bash
# Regenerates the meshopt fixtures from source.glb with the reference encoders, and their decoded twins with
# the reference decoder (gltf-transform reads EXT_meshopt_compression through meshoptimizer's own decoder and
# `copy` writes the data uncompressed). Needs node and npm; the tests only read the committed files.
#
#   python tests/data/meshopt/make_source.py && tests/data/meshopt/make.sh
#
# Made with @gltf-transform/cli 4.5.1, gltfpack 1.3.0 (meshoptimizer 1.2.0).
set -euo pipefail
cd "$(dirname "$0")"
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
(cd "$tmp" && npm install --silent --no-audit --no-fund @gltf-transform/cli@4.5.1 gltfpack@1.3.0)
bin=$tmp/node_modules/.bin
# gltfpack: quantised attributes, 16-bit octahedral normals, quaternion / exponential animation filters
"$bin/gltfpack" -i source.glb -o gltfpack.glb -cc -vn 16 -kn -km
# gltf-transform: 8-bit octahedral normals and the INDICES mode (the triangle strip)
"$bin/gltf-transform" meshopt source.glb gltf_transform.glb
for f in gltfpack gltf_transform; do
    "$bin/gltf-transform" copy "$f.glb" "${f}_decoded.glb"
done
