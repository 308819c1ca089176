"""User XML (camera files, Metashape project documents) parsed with defusedxml.

Expat alone expands internal entities (a "billion laughs" document) and reads a DTD; defusedxml refuses a
DTD, any entity declaration and external references before anything is expanded. Camera XML and project
documents never carry a DTD, so a document with one is refused with an InputError naming the file.
"""
from __future__ import annotations

import xml.etree.ElementTree as ET

from defusedxml import DefusedXmlException
from defusedxml.ElementTree import fromstring

from core.errors import InputError


def parse_user_xml(text: str | bytes, source, element: str = "xml") -> ET.Element:
    """XML text -> its root element (a standard ElementTree element); InputError(source, element, ...) for a
    DTD, an entity declaration, an external reference, a document that is not well-formed or cannot be
    decoded."""
    try:
        return fromstring(text, forbid_dtd=True, forbid_entities=True, forbid_external=True)
    except DefusedXmlException as exc:
        raise InputError(source, element, f"refused: {type(exc).__name__} ({exc}); camera files and Metashape "
                         "projects carry no DTD or entity declarations") from None
    except ET.ParseError as exc:
        raise InputError(source, element, f"not well-formed XML (truncated?): {exc}") from None
    except (LookupError, ValueError) as exc:  # e.g. an unknown encoding in the XML declaration
        raise InputError(source, element, f"cannot decode XML: {exc}") from None
