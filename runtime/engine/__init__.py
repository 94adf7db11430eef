"""The inference engine: model file, backends, cost volume, tiling, memory, estimators and the scene driver."""
