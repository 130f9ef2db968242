"""seaservo package."""
