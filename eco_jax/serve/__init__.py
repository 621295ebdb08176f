"""Network servers and driver wrappers: ECO on a simulator's own wire, each a thin shell over an
adapter.

``serve.alpasim``: a gRPC proxy speaking AlpaSim's ``egodriver.EgodriverService`` between the
runtime and a driver (``eco-jax serve alpasim``). ``serve.driver``: ``EcoDriver``, ECO inside the
driver's own process, a carla-driver-interface ``BaseDriver`` wrapping another one (served by
``carla-driver-interface serve --policy eco_jax.serve.driver:from_spec``). Both need the
``alpasim`` extra (``pip install -e ".[alpasim]"``: carla-driver-interface, grpcio); this package
imports nothing from it until one of them is imported.
"""
