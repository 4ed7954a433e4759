"""The HDF5 data-set schema: :class:`DatasetWriter` for collection, :func:`open_dataset` for training."""

from wmvae.data.dataset import (
    ACTION_DIM,
    SCHEMA_VERSION,
    Dataset,
    DatasetError,
    DatasetMismatchError,
    DatasetSpec,
    open_dataset,
)
from wmvae.data.writer import DatasetWriter, write_data_set

__all__ = [
    "ACTION_DIM",
    "SCHEMA_VERSION",
    "Dataset",
    "DatasetError",
    "DatasetMismatchError",
    "DatasetSpec",
    "DatasetWriter",
    "open_dataset",
    "write_data_set",
]
