"""The place database: descriptors and positions in a faiss index, and the recogniser."""
