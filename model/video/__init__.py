"""Video encoders: framed silhouettes (or video features) -> the tokens the DiT cross-attends to."""

from model.video.silhouette_encoder import (
    SilhouetteEncoder,
    SilhouetteEncoder_small,
    SilhouetteEncoderConfig,
    condition_silhouette,
    silhouette_encoder_config,
)

__all__ = [
    "SilhouetteEncoder",
    "SilhouetteEncoderConfig",
    "condition_silhouette",
    "SilhouetteEncoder_small",
    "silhouette_encoder_config",
]
