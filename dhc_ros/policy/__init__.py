"""The DHC policy: the network, its checkpoint formats (one loader) and inference."""
