"""Diagnostics of trained work folders and bundles, apart from the pipeline that builds them."""
