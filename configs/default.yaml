# Defaults of docs/design.md; every other preset starts from here.
name: default
