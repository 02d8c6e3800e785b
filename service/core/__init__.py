"""The filter core (docs/design.md, "The algorithm"): ACI, PGD, the latent model over the
bundle's networks, and the batched safety filter with its units. It reads the bundle (its
networks and defaults) and the wire's filter names, and knows nothing of transports or episodes."""
