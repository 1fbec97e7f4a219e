"""sfcrp_jax: SFCrP (scene-flow Transformer + flow-conditioned diffusion policy) in JAX/Flax.

Importing the package is cheap and does not import jax; submodules that need jax import it.
"""
__version__ = "0.1.0"
