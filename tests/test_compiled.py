"""The compiled-kernel decorator: cached where it can be, compiled per process where it cannot."""
from glossscan_core.compiled import kernel


def test_a_kernel_without_a_cache_location_still_compiles():
    """A function with no source file (as a read-only install without a writable home looks to
    numba) cannot be cached: numba refuses at decoration; the kernel compiles on its first call."""
    namespace = {}
    exec("def add_one(x):\n    return x + 1\n", namespace)
    compiled = kernel()(namespace["add_one"])
    assert compiled(41) == 42
    assert compiled.signatures      # compiled to machine code, not run as Python
    assert type(compiled._cache).__name__ == "NullCache"


def test_a_kernel_in_a_module_is_cached():
    from glossscan_core.gloss import pixel_lm
    assert pixel_lm.fit_pixels_kernel._cache is not None
    assert type(pixel_lm.fit_pixels_kernel._cache).__name__ == "FunctionCache"
