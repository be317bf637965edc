"""preflab's web side: the labelling server, its REST API and the data layer.

Never imports ``trainer``: the server must start without torch or MuJoCo.
"""
