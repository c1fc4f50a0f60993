"""ellipslepc: mechanics of jammed packings of frictionless ellipses and prolate ellipsoids."""
__version__ = "0.1.0"
