"""PyTorch reference of the ARDuP networks for ardup-gpu (parity fixtures, training)."""

from . import diffusion, export, idm, nn, text, unet, vae  # noqa: F401

__all__ = ["diffusion", "export", "idm", "nn", "text", "unet", "vae"]
