"""Model development for cvmrdesc: the network, training data, training, export and evaluation."""
