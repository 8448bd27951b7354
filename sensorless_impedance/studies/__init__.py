"""Studies built on the core: the paper experiment, replay of a bag through an observer, model
mismatch."""
