"""The frozen CNN image encoder: the model, its bandit pretraining (`vo-rl pretrain-encoder`), its embedding cache (`vo-rl embed`)."""
