"""geonn_ros: geometric NN formation control on matrix Lie groups."""
