"""The built-in synthetic world: procedural rooms and their furniture, free-space navigation, kinematic human
motion, text annotations and the world builder that writes them as a dataset.

- :mod:`scemos_jax.synth.rooms`: procedural rooms (floor, walls, box-built furniture, interaction targets);
- :mod:`scemos_jax.synth.furniture`: the furniture catalogue's geometry (parts and targets from the metadata);
- :mod:`scemos_jax.synth.navigation`: free space, collision-free walking paths, surface heights;
- :mod:`scemos_jax.synth.motion`: the kinematic motion synthesiser (actions -> a 22-joint motion);
- :mod:`scemos_jax.synth.texts`: text templates of the action segments;
- :mod:`scemos_jax.synth.world`: ``build_world``, the synthetic dataset (``scemos data synth``).
"""
