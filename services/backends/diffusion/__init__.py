"""The Diffusion Policy backend (`diffusion`): network, model, training, backend (docs/diffusion_policy.md)."""
