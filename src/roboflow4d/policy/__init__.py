"""Flow-conditioned action policies: Diffusion Policy (1D UNet) and a DiT policy (paper §3.3)."""
