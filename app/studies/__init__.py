"""Study links: a link an operator posts on a study platform (Prolific, MTurk-style).

The flow, in the order a participant goes through it:

1. The operator creates a study for an experiment (``POST /api/v1/experiments/{id}/studies``
   or ``preflab study create``): instructions, consent text, a quota of usable labels per
   participant, a completion code and/or a completion URL, and the names of the link's
   query parameters the platform fills in. It gets a random link ``/s/<slug>``.
2. The platform sends a participant to ``/s/<slug>?PROLIFIC_PID=...`` (``pages.py``): their
   id is checked (``participants.py``), their own labeller is made (rate limited,
   ``ratelimit.py``) or found, and the browser is signed in as it (``app.websession``).
3. They read the instructions and consent (a form with the session's CSRF token); before
   that the queue gives them nothing (``quota.py``, hooked into ``app.assignment``).
4. They label on the ordinary labelling page. Once they have given the quota of usable
   labels the queue gives them nothing more, and the page sends them back to the link,
   which shows the completion code or redirects to the completion URL, every time after.
"""
