"""The receding-horizon tracking controller (paper Sections 3-5) and its process."""
