# Defaults of DESIGN.md; every other preset starts from here.
name: default
