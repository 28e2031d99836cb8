"""Components shared by policy families: step embedding, temporal U-Net, diffusion schedulers,
the rectified-flow sampler, observation and image encoders and the diffusion head."""

from .diffusion import DiffusionSampler, SchedulerConfig
from .embedding import SinusoidalEmbedding, sinusoidal_embedding
from .encoders import ObsEncoderConfig, ObservationEncoder, PointMLPEncoder, StateEncoder
from .flow import FlowConfig, FlowSampler
from .head import DiffusionHead
from .image import ImageEncoder, ImageEncoderConfig, ResNet18Trunk, crop_images
from .unet1d import ConditionalUnet1D, UNetConfig

__all__ = [
    "ConditionalUnet1D",
    "DiffusionHead",
    "DiffusionSampler",
    "FlowConfig",
    "FlowSampler",
    "ImageEncoder",
    "ImageEncoderConfig",
    "ObsEncoderConfig",
    "ObservationEncoder",
    "PointMLPEncoder",
    "ResNet18Trunk",
    "SchedulerConfig",
    "SinusoidalEmbedding",
    "StateEncoder",
    "UNetConfig",
    "crop_images",
    "sinusoidal_embedding",
]
