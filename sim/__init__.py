"""The simulation layer: LIBERO task environments (``sim.envs``), their render level of detail
(``sim.render_lod``), robosuite's numpy-2 fixes (``sim.compat``) and the scripted experts (``sim.experts``).

It sits below ``eval`` and ``pipeline`` and imports neither (docs/ARCHITECTURE.md, the import rule). Importing
it has no side effects: ``sim.runtime.prepare_simulator()`` sets up headless rendering and the fixes, and every
entry point that starts MuJoCo calls it first.
"""
