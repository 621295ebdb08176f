"""Network servers: ECO on a simulator's own wire, each a thin shell over an adapter.

``serve.alpasim``: a gRPC proxy speaking AlpaSim's ``egodriver.EgodriverService`` between the
runtime and a driver (``eco-jax serve alpasim``). It needs the ``alpasim`` extra
(``pip install -e ".[alpasim]"``: carla-driver-interface, grpcio); this package imports nothing
from it until ``eco_jax.serve.alpasim`` is imported.
"""
