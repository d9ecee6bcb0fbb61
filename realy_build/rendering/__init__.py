"""Rendering with Blender, in four modules by what they need: ``plan`` (numpy only), ``scene`` (the
Blender scene, bpy), ``views`` (the render stage) and ``cli``. ``realy_build/render.py`` is the
script users run with ``blender -b -P``."""
