"""Training of the ``small`` preset: VAE, latent statistics, DiT with the silhouette encoder, evaluation.

Modules: ``data`` (clips -> prepared, normalised training items and padded batches), ``metrics``
(EucD), ``schedule`` (warm-up + cosine), ``checkpoint`` (resumable state), ``vae_trainer``,
``latents`` (latent extraction and statistics), ``dit_trainer``, ``generate`` (sampling one clip),
``evaluate`` and ``bundle`` (the bundled weights file).
"""
