"""Everything that trains: data sets, the synthetic world, generator and renderer
training, dancer preparation from video and evaluation. Nothing imports this package."""
