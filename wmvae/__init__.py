"""WM-VAE core: world model (frozen DINOv2 + ViT predictor), VAE novelty detector, decoder,
CEM planner with the novelty cost, data and training. Imports neither FastAPI nor gRPC."""

__version__ = "0.1.0"
