import protocol  # noqa: F401  (first: it holds numpy's SIMD dispatch below AVX-512, protocol/__init__.py)
