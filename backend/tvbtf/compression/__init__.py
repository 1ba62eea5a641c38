"""From rectified images to a package: assemble (out-of-core matrices), pca (streamed PCA),
warp (per-texel time-warp maps), compress (the package), memory (budgets).

It imports neither tvbtf.simulation nor tvbtf.quality."""
