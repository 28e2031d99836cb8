"""Components shared by policy families: step embedding, temporal U-Net, diffusion schedulers,
observation encoders and the diffusion head."""

from .diffusion import DiffusionSampler, SchedulerConfig
from .embedding import SinusoidalEmbedding, sinusoidal_embedding
from .encoders import ObsEncoderConfig, ObservationEncoder, PointMLPEncoder, StateEncoder
from .head import DiffusionHead
from .unet1d import ConditionalUnet1D, UNetConfig

__all__ = [
    "ConditionalUnet1D",
    "DiffusionHead",
    "DiffusionSampler",
    "ObsEncoderConfig",
    "ObservationEncoder",
    "PointMLPEncoder",
    "SchedulerConfig",
    "SinusoidalEmbedding",
    "StateEncoder",
    "UNetConfig",
    "sinusoidal_embedding",
]
