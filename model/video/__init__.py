"""Video encoders: framed silhouettes (or video features) -> the tokens the DiT cross-attends to."""

from model.video.silhouette_encoder import (
    SilhouetteEncoder,
    SilhouetteEncoder_small,
    SilhouetteEncoderConfig,
    silhouette_encoder_config,
)

__all__ = [
    "SilhouetteEncoder",
    "SilhouetteEncoderConfig",
    "SilhouetteEncoder_small",
    "silhouette_encoder_config",
]
