"""File formats: MVSNet cam and pair files, PFM, images, PLY point clouds, atomic writes and run-folder records."""
