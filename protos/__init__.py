"""The wire format shared by the server and the client: the gRPC service definition
(``wmvae/v1/planner.proto``) and the Python code generated from it (``protos.grpc_gen``)."""
