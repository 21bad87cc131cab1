"""mindvla-jax: a JAX reimplementation of MindVLA-U1, a unified streaming vision-language-action model."""

__version__ = "0.1.0"
