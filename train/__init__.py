"""The policy (encoders, FiLM, GPT-2 temporal decoder, GMM head), presets, pretraining and lifelong trainers."""
