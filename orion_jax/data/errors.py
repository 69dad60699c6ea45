"""The error of a dataset that cannot be used as it is (shared by the disk source's modules)."""


class DatasetError(ValueError):
    """A dataset file or folder that cannot be used as it is (the message names it)."""
