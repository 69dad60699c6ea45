"""Small MLP heads on the context vector z_t: temporal distance (NoMaD) and waypoints (ViNT)."""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp


class DistanceHead(nn.Module):
    """z [B, D] -> predicted temporal distance [B] (MLP D -> 64 -> 16 -> 1, ReLU).

    The last layer computes in float32 whatever ``dtype`` is: the navigator takes the
    argmin of these distances over the window's nodes, and bf16 rounds 16..32 to 1/8 of a
    frame, so nearby nodes would tie.
    """

    hidden: tuple[int, ...] = (64, 16)
    dtype: jnp.dtype = jnp.float32

    @nn.compact
    def __call__(self, z: jax.Array) -> jax.Array:
        x = z
        for i, width in enumerate(self.hidden):
            x = nn.relu(nn.Dense(width, dtype=self.dtype, name=f"fc{i}")(x))
        return nn.Dense(1, dtype=jnp.float32, name="out")(x)[..., 0]


class ActionHead(nn.Module):
    """ViNT-style regression: z [B, D] -> normalised waypoint deltas [B, horizon, 2].

    The hidden widths are ViNT's decoder MLP (256, 128, 64, 32, ReLU). The output lives in the
    same normalised-delta space as the diffusion decoder's samples, so both policies decode
    actions the same way (unnormalise, then cumulative sum). The last layer computes in
    float32 whatever ``dtype`` is, as the distance head's does.

    It is not ViNT's own decoder: that flattens every context token into one Linear before
    the MLP and reads the distance off the MLP's last hidden layer; here the MLP reads the
    pooled context z (the family NoMaD's heads share, REFERENCE sec. 6) and the distance is
    the NoMaD distance head's.
    """

    horizon: int = 8
    action_dim: int = 2
    hidden: tuple[int, ...] = (256, 128, 64, 32)
    dtype: jnp.dtype = jnp.float32

    @nn.compact
    def __call__(self, z: jax.Array) -> jax.Array:
        x = z
        for i, width in enumerate(self.hidden):
            x = nn.relu(nn.Dense(width, dtype=self.dtype, name=f"fc{i}")(x))
        x = nn.Dense(self.horizon * self.action_dim, dtype=jnp.float32, name="out")(x)
        return x.reshape(x.shape[:-1] + (self.horizon, self.action_dim))
