"""The engine: voxels, models, suggestion pipeline. Pure numpy/torch/scikit-image; never bpy."""
