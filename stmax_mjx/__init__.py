"""stmax-mjx: SoftTreeMax policy gradient for continuous control on MuJoCo MJX."""

__version__ = "0.1.0"
