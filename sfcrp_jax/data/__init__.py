"""Dataset store (numpy + zarr; never imports jax) and, in ``loader``, the grain data loaders."""
from sfcrp_jax.data.errors import EpisodeValidationError, StoreError
from sfcrp_jax.data.store import (PREDICTED_FLOW_LAYOUT, DatasetReader, DatasetWriter, Episode,
                                  EpisodeInfo)

__all__ = ["Episode", "EpisodeInfo", "DatasetWriter", "DatasetReader", "StoreError",
           "EpisodeValidationError", "PREDICTED_FLOW_LAYOUT"]
