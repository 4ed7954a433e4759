"""The WM-VAE model server: one engine with iteration-level batching behind HTTP and gRPC.

- :mod:`server.engine`: the transport-free engine (queue, admission, CEM iteration loop);
- :mod:`server.http_app`: the FastAPI app (``create_app``);
- :mod:`server.grpc_service`: the ``wmvae.v1.Planner`` gRPC service (``create_grpc_server``);
- :mod:`server.runtime`: both transports over one engine in one asyncio loop;
- :mod:`server.cli`: ``wmvae serve``.

The wire format is documented in ``server/README.md``.
"""
