"""CUDA C sources of the GPU stages, installed as ``pbfcli.kernels`` (read as resources)."""
