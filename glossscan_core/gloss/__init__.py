"""Gloss: specular separation and the simplified Torrance–Sparrow σ, k (paper §3.3).

:mod:`.separation` takes the diffuse part off the reflector pass (dichromatic model);
:mod:`.fit` holds the σ, k fits (the paper's line fit of eq. 5 per region and per pixel, the
search and the joint region fit under the full model, the reflector-only lobe fit, the goniometric
fit of a flat patch);
:mod:`.refine` refines normals and albedo under the full model (Lambert + lobe), and fits σ, k
jointly with the in-plane normals when every light lies in one plane.
"""
