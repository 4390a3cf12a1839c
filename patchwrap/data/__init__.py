"""Data on disk: the manifest schema of a data set folder and the atomic writers of predictions."""
