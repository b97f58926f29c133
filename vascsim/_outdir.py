"""Output folders that appear whole or not at all (the writers live in :mod:`recon._files`)."""

from recon._files import atomic_write_bytes, staged_output_dir

__all__ = ["staged_output_dir", "atomic_write_bytes"]
