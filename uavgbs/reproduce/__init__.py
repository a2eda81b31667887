"""The reproduction of the seed paper's experiments (``uavgbs reproduce``)."""
