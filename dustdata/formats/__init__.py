"""Bytes <-> records, one package per format; each format's reader and writer side by side.

Nothing here knows Frames, configs or datasets: formats are the layer every source and the
simulator build on.
"""
