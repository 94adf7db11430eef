"""Scene layouts on disk: MVSNet scene folders, the DTU training layout and COLMAP sparse models (reading)."""
