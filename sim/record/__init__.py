"""Recordings and what is made from them: the MCAP writer and reader, the Foxglove
channels and live view, replay, the summary and figures, and movies.
"""
