"""torchrl_a2: explain recurrent RL control policies by extracting their cyclic switchings (A²)."""
__version__ = "0.1.0"
