"""orion-jax: ORION ordinal neural-collapse pretraining and NoMaD in JAX, with an MJX arena."""

__version__ = "0.1.0"


def _source_digest() -> str:
    from pathlib import Path

    from orion_jax.versions import tree_digest

    return tree_digest(Path(__file__).resolve().parent)


# the code this process runs, hashed at import (versions.source_digest)
SOURCE_DIGEST = _source_digest()
