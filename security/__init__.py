"""Security tooling of an odvs site: the site authority (CA, node certificates, the policy-signing
key), the Zenoh access control generated per role, the TLS fragment of a node, and the signing and
checking of pushed policy records (``authority``); ``odvs-site`` (``cli``).

The signature's format (what is signed, how it travels in a record) is part of the wire contract
and is defined in ``protocol.policy_record``; this package holds the keys and does the cryptography.
"""
