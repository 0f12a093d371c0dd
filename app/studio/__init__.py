"""The studio: the master server, its session store and accounts, and the browser console."""
