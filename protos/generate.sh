#!/bin/sh
# Regenerate protos/grpc_gen from protos/wmvae/v1/planner.proto (needs grpcio-tools).
set -e
cd "$(dirname "$0")/.."
exec python protos/generate.py "$@"
