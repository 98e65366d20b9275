"""torch models: backbones, checkpoints, embedding heads, memorability, the shared inference engine."""
