"""Whole farms: several drives, blocks found from them (or given), one grid per block.

:mod:`orchardmap.farm.drives` finds the drives among files, folders and globs and reads their
tracks; :mod:`orchardmap.farm.blocks` finds the blocks; :mod:`orchardmap.farm.build` builds
each drive's part of each block and merges them into ``farm/<block>/map_<voxel>.parquet`` and
``farm/blocks.gpkg``; :mod:`orchardmap.farm.merge` merges maps by their sums
(``orchardmap merge``).
"""
