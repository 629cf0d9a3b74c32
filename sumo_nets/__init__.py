"""SUMO networks of the sites: plain-XML sources per site (``sumo_nets/<site>/``) and the netconvert
builder (``sumo_nets.build.build_net``); built nets are cached in ``sumo_nets/_build/``
(or ``build.user_build_dir()`` where that cannot be written)."""
