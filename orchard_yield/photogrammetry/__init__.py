"""Photogrammetry: photos and videos → camera poses and a metric, coloured point cloud with pycolmap
(image reading and EXIF/XMP, SfM, dense points, georeferencing, video frames). The `reconstruct`
stage (orchard_yield.stages.reconstruct) drives it."""
