#!/usr/bin/env bash
# Regenerates the protobuf Python classes (and .pyi stubs) of womd_io from our .proto files.
# Usage: uv run bash tools/gen_protos.sh
set -euo pipefail
cd "$(dirname "$0")/.."
src=packages/womd_io/src
python -m grpc_tools.protoc -I "$src" --python_out="$src" --pyi_out="$src" "$src"/womd_io/proto/*.proto
echo "generated: $(ls "$src"/womd_io/proto/*_pb2.py | tr '\n' ' ')"

# sparmodel: the WOMD motion challenge submission schema (package sparmodel.waymo).
sm=packages/sparmodel/src
python -m grpc_tools.protoc -I "$sm" --python_out="$sm" --pyi_out="$sm" "$sm"/sparmodel/proto/*.proto
for f in "$sm"/sparmodel/proto/*_pb2.py "$sm"/sparmodel/proto/*_pb2.pyi; do
  # generated code: keep it out of the linter (the root ruff config only excludes womd_io's)
  if ! head -n 1 "$f" | grep -q '^# ruff: noqa'; then
    { echo '# ruff: noqa'; cat "$f"; } > "$f.tmp" && mv "$f.tmp" "$f"
  fi
done
echo "generated: $(ls "$sm"/sparmodel/proto/*_pb2.py | tr '\n' ' ')"
