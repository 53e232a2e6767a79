"""The demo: data, training of TransLoc3D and MinkLoc3D, evaluation and pictures in one command."""
