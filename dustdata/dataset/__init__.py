"""The dataset on disk: config, the Parquet store, manual labels, manifest, ground truth, splits."""
