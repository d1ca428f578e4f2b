"""Box coder, target assignment, losses and post-processing shared by the point heads."""
