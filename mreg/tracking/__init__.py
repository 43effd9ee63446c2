"""The online tracking pipeline: localise -> crop -> segment -> register -> filter, frame by frame."""
