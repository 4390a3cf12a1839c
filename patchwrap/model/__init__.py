"""The model contract: the adapter base class, a model's input constraints, fitting patches to the network
input, the adapter registry (with entry points) and local checkpoint loading."""
