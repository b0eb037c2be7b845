"""Importers into the dataset format: PQ-NET HDF5 (voxels), OBJ part groups, .blend collections.

Each importer reports problems (bad file, one-part shape, unlabelled faces, non-mesh object,
empty collection) as warnings naming the offending item, and imports everything else.
"""
