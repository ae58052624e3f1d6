"""Bottom layer: the latent feature store (schema, writer, reader, replay index sets, similarity)
and the persistence helpers every layer uses. Knows nothing of models or simulators."""
