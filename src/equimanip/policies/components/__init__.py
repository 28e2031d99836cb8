"""Components shared by policy families: step embedding, temporal U-Net, diffusion schedulers,
the rectified-flow sampler, observation, image and language encoders and the diffusion head."""

from .diffusion import DiffusionSampler, SchedulerConfig
from .embedding import SinusoidalEmbedding, sinusoidal_embedding
from .encoders import ObsEncoderConfig, ObservationEncoder, PointMLPEncoder, StateEncoder
from .flow import FlowConfig, FlowSampler
from .head import DiffusionHead
from .image import ImageEncoder, ImageEncoderConfig, ResNet18Trunk, crop_images, rotate_images
from .language import (
    ENCODERS,
    MINILM_DIM,
    LanguageConditioner,
    LanguageConfig,
    LanguageTable,
    MiniLMTokenEncoder,
    build_language,
    minilm_available,
    resolve_language_encoder,
)
from .unet1d import ConditionalUnet1D, UNetConfig

__all__ = [
    "ENCODERS",
    "MINILM_DIM",
    "ConditionalUnet1D",
    "DiffusionHead",
    "DiffusionSampler",
    "FlowConfig",
    "FlowSampler",
    "ImageEncoder",
    "ImageEncoderConfig",
    "LanguageConditioner",
    "LanguageConfig",
    "LanguageTable",
    "MiniLMTokenEncoder",
    "ObsEncoderConfig",
    "ObservationEncoder",
    "PointMLPEncoder",
    "ResNet18Trunk",
    "SchedulerConfig",
    "SinusoidalEmbedding",
    "StateEncoder",
    "UNetConfig",
    "build_language",
    "crop_images",
    "rotate_images",
    "minilm_available",
    "resolve_language_encoder",
    "sinusoidal_embedding",
]
