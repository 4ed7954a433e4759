"""Generated gRPC code of ``protos/wmvae/v1/planner.proto`` (regenerate with ``protos/generate.sh``)."""
