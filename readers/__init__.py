"""What several stages share, so that no stage module imports another: readers of declared outputs
(``readers.outputs``) and the profile sections more than one stage reads (``readers.sections``).

A layer between the libraries and the framework below and ``stages`` above: it imports the domain
packages and ``pipeline`` (for the ``Artifact`` handle), never a stage.
"""
