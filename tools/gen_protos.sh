#!/usr/bin/env bash
# Regenerates the protobuf Python classes (and .pyi stubs) of womd_io from our .proto files.
# Usage: uv run bash tools/gen_protos.sh
set -euo pipefail
cd "$(dirname "$0")/.."
src=packages/womd_io/src
python -m grpc_tools.protoc -I "$src" --python_out="$src" --pyi_out="$src" "$src"/womd_io/proto/*.proto
echo "generated: $(ls "$src"/womd_io/proto/*_pb2.py | tr '\n' ' ')"
