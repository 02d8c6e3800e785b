"""Task definitions of the training pipeline (training/pipeline.py): one module per robot."""
