"""The study app's page: plain HTML, CSS and one script (static/), served by service.api.participation."""
