"""Gloss: specular separation and the simplified Torrance–Sparrow σ, k (paper §3.3).

:mod:`.separation` takes the diffuse part off the reflector pass (dichromatic model);
:mod:`.fit` holds the σ, k fits (the paper's line fit of eq. 5 per region and per pixel, the
search and the joint region fit under the full model, the reflector-only lobe fit, the goniometric
fit of a flat patch);
:mod:`.refine` refines normals and albedo under the full model (Lambert + lobe), and fits σ, k
jointly with the in-plane normals when every light lies in one plane.
"""
from .fit import (GlossFit, fit_gonio_series, fit_reflector_lobe, fit_region, fit_region_model, local_maps,
                  search_gloss)
from .refine import fit_in_plane_model, refine_in_plane, refine_pixels
from .separation import separate_specular, specular_from_residual, specular_residual

__all__ = ["GlossFit", "fit_region", "local_maps", "search_gloss", "fit_region_model", "fit_reflector_lobe",
           "fit_gonio_series", "refine_pixels", "refine_in_plane", "fit_in_plane_model", "separate_specular",
           "specular_residual", "specular_from_residual"]
