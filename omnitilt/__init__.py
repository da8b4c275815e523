"""omnitilt: the command line, the process launcher, benchmarks and experiments."""

__version__ = "0.1.0"
