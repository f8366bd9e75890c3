"""Native kernels behind the networks (optional; every caller has an XLA fall-back)."""
