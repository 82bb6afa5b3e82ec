//! Who gets a connection slot: the two phases' slots, the per-peer cap, and
//! which idle connection gives its slot to a newcomer (see the parent
//! module's docs); [`Vouched`] marks a connection a client's.

use super::*;

/// Why a connection was closed without being served.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub(crate) enum Refusal {
    #[error("its peer address already has --max-connections-per-peer ({0}) connections open")]
    PerPeer(usize),
    #[error("--max-connections ({0}) connections are in their handshake, none of them older than --evict-idle-after")]
    Handshakes(usize),
    #[error(
        "--max-connections ({0}) connections are established, each of them has made a request or is younger than \
         --evict-idle-after"
    )]
    Established(usize),
}

/// The peer a per-peer cap counts: an IPv4 address (an IPv4-mapped IPv6 one
/// included), or the /64 of an IPv6 address (what one host is usually given).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub(super) struct PeerKey(IpAddr);

impl PeerKey {
    pub(super) fn of(ip: IpAddr) -> Self {
        match ip.to_canonical() {
            IpAddr::V6(v6) => {
                let s = v6.segments();
                PeerKey(IpAddr::V6(Ipv6Addr::new(s[0], s[1], s[2], s[3], 0, 0, 0, 0)))
            }
            v4 => PeerKey(v4),
        }
    }
}

/// Phases of a connection ([`Tracked::state`]); changed only under the
/// registry's lock, read anywhere.
pub(super) const HANDSHAKE: u8 = 0;
/// Established, no authenticated request yet: may be evicted.
pub(super) const IDLE: u8 = 1;
/// Established, has made an authenticated request: never evicted.
pub(super) const ACTIVE: u8 = 2;
/// Evicted or refused: holds no slot, and its next read or write fails.
pub(super) const CLOSING: u8 = 3;

/// One connection as the admission sees it.
#[derive(Debug)]
pub(crate) struct Tracked {
    /// Accept order: the oldest connection has the smallest.
    pub(super) id: u64,
    pub(super) accepted: Instant,
    pub(super) peer: PeerKey,
    /// (local, remote): how a request finds its connection.
    pub(super) addrs: Option<(SocketAddr, SocketAddr)>,
    pub(super) state: AtomicU8,
    /// Woken when the connection is closed from outside (evicted, refused).
    pub(super) waker: Mutex<Option<Waker>>,
}

impl Tracked {
    pub(super) fn state(&self) -> u8 {
        self.state.load(Ordering::Acquire)
    }

    pub(super) fn closing(&self) -> bool {
        self.state() == CLOSING
    }

    /// Marks the connection closed (under the registry's lock) and wakes its task.
    pub(super) fn close(&self) {
        self.state.store(CLOSING, Ordering::Release);
        let waker = self.waker.lock().unwrap_or_else(PoisonError::into_inner).take();
        if let Some(waker) = waker {
            waker.wake();
        }
    }

    /// Registers `cx` to be woken by [`close`](Self::close); true when the
    /// connection is closing already.
    pub(super) fn watch(&self, cx: &Context<'_>) -> bool {
        {
            let mut slot = self.waker.lock().unwrap_or_else(PoisonError::into_inner);
            match &*slot {
                Some(w) if w.will_wake(cx.waker()) => {}
                _ => *slot = Some(cx.waker().clone()),
            }
        }
        // Read after registering: a close in between has found the waker.
        self.closing()
    }
}

/// The slots of both phases and the per-peer counts. A connection is counted
/// (in one phase and in its peer's count) from its accept until it is closed:
/// when its socket goes ([`Admission::release`]), or as soon as it is marked
/// closing (evicted, refused), so that its successor is admitted at once.
#[derive(Debug, Default)]
pub(super) struct Registry {
    pub(super) next_id: u64,
    /// Connections in their handshake, by accept order.
    pub(super) handshaking: BTreeMap<u64, Arc<Tracked>>,
    /// Established connections without a request yet, by accept order.
    pub(super) idle: BTreeMap<u64, Arc<Tracked>>,
    /// Established connections (idle or active) holding a slot.
    pub(super) established: usize,
    pub(super) per_peer: HashMap<PeerKey, usize>,
}

impl Registry {
    /// Whether `t` has been open `grace` without a request at `now`.
    pub(super) fn expired(t: &Tracked, grace: Duration, now: Instant) -> bool {
        now.saturating_duration_since(t.accepted) >= grace
    }

    /// The oldest of `pool` if it is past `grace` at `now`, taken out.
    pub(super) fn take_expired(pool: &mut BTreeMap<u64, Arc<Tracked>>, grace: Duration, now: Instant) -> Option<Arc<Tracked>> {
        let entry = pool.first_entry()?;
        Self::expired(entry.get(), grace, now).then(|| entry.remove())
    }

    /// The oldest connection of `peer` that has made no request and is past
    /// `grace` at `now` (in its handshake or idle), taken out with its slot.
    pub(super) fn take_expired_of(&mut self, peer: PeerKey, grace: Duration, now: Instant) -> Option<Arc<Tracked>> {
        // By accept order: a peer's first entry in a pool is its oldest there.
        let oldest = |pool: &BTreeMap<u64, Arc<Tracked>>| {
            pool.values().find(|t| t.peer == peer).filter(|t| Self::expired(t, grace, now)).map(|t| t.id)
        };
        match (oldest(&self.handshaking), oldest(&self.idle)) {
            (Some(h), i) if i.is_none_or(|i| h < i) => self.handshaking.remove(&h),
            (_, Some(i)) => {
                self.established -= 1;
                self.idle.remove(&i)
            }
            _ => None,
        }
    }

    /// Marks `t` (out of its phase already) closing and stops counting it for its peer.
    pub(super) fn close(&mut self, t: &Tracked) {
        t.close();
        if let Some(n) = self.per_peer.get_mut(&t.peer) {
            *n -= 1;
            if *n == 0 {
                self.per_peer.remove(&t.peer);
            }
        }
    }
}

/// What [`Admission::accept`] closed to admit a connection.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub(super) struct Evicted {
    /// The peer's own oldest idle connection (the peer was at its cap).
    pub(super) own: bool,
    /// The oldest connection in its handshake (that phase was full).
    pub(super) handshake: bool,
}

/// The admission of connections: the registry behind one lock, and the
/// address index requests are matched with behind another (read on every
/// request, so it is kept apart from the accept path's lock).
#[derive(Debug)]
pub(crate) struct Admission {
    pub(super) limits: ConnectionLimits,
    pub(super) rules: ConnectionAdmission,
    pub(super) registry: Mutex<Registry>,
    pub(super) by_addr: RwLock<HashMap<(SocketAddr, SocketAddr), Arc<Tracked>>>,
    /// When each kind of warning (accept errors, refusals, evictions) was last logged.
    pub(super) warned: Mutex<Warned>,
}

impl Admission {
    pub(crate) fn new(limits: ConnectionLimits, rules: ConnectionAdmission) -> Self {
        let limits = ConnectionLimits { max_connections: limits.max_connections.max(1), ..limits };
        let rules = ConnectionAdmission { max_per_peer: rules.max_per_peer.max(1), ..rules };
        Self { limits, rules, registry: Mutex::default(), by_addr: RwLock::default(), warned: Mutex::default() }
    }

    /// Whether the warning chosen by `which` is due again (at most one per
    /// [`WARN_EVERY`] of each kind).
    pub(super) fn warn_due(&self, which: impl FnOnce(&mut Warned) -> &mut Option<Instant>) -> bool {
        due(which(&mut self.warned.lock().unwrap_or_else(PoisonError::into_inner)))
    }

    pub(super) fn registry(&self) -> std::sync::MutexGuard<'_, Registry> {
        // The registry's invariants hold between statements: a panic
        // elsewhere while it was held leaves it usable.
        self.registry.lock().unwrap_or_else(PoisonError::into_inner)
    }

    /// A new connection from `peer` at `now`: admitted into the handshake
    /// phase (saying what was closed to make room), or refused. A peer at its
    /// cap makes room from its own idle connections only.
    pub(super) fn accept(&self, local: Option<SocketAddr>, peer: SocketAddr, now: Instant) -> Result<(Arc<Tracked>, Evicted), Refusal> {
        let key = PeerKey::of(peer.ip());
        let grace = self.rules.evict_idle_after;
        let mut registry = self.registry();
        let mut evicted = Evicted::default();
        if registry.per_peer.get(&key).copied().unwrap_or(0) >= self.rules.max_per_peer {
            let victim = registry.take_expired_of(key, grace, now).ok_or(Refusal::PerPeer(self.rules.max_per_peer))?;
            registry.close(&victim);
            evicted.own = true;
        }
        if registry.handshaking.len() >= self.limits.max_connections {
            let victim =
                Registry::take_expired(&mut registry.handshaking, grace, now).ok_or(Refusal::Handshakes(self.limits.max_connections))?;
            registry.close(&victim);
            evicted.handshake = true;
        }
        let id = registry.next_id;
        registry.next_id += 1;
        let tracked = Arc::new(Tracked {
            id,
            accepted: now,
            peer: key,
            addrs: local.map(|l| (l, peer)),
            state: AtomicU8::new(HANDSHAKE),
            waker: Mutex::new(None),
        });
        registry.handshaking.insert(id, tracked.clone());
        *registry.per_peer.entry(key).or_insert(0) += 1;
        drop(registry);
        if let Some(addrs) = tracked.addrs {
            self.by_addr.write().unwrap_or_else(PoisonError::into_inner).insert(addrs, tracked.clone());
        }
        Ok((tracked, evicted))
    }

    /// The end of `tracked`'s handshake at `now`: it takes an established
    /// slot, from the oldest idle connection past the grace if there is no
    /// free one (then `Ok(true)`), or is refused (and marked closing). A
    /// connection past its handshake already is left as it is.
    pub(super) fn establish(&self, tracked: &Tracked, now: Instant) -> Result<bool, Refusal> {
        let mut registry = self.registry();
        if tracked.state() != HANDSHAKE {
            return Ok(false);
        }
        let me = registry.handshaking.remove(&tracked.id);
        let mut evicted = false;
        if registry.established >= self.limits.max_connections {
            match Registry::take_expired(&mut registry.idle, self.rules.evict_idle_after, now) {
                // Its slot passes to the new connection.
                Some(victim) => {
                    registry.close(&victim);
                    evicted = true;
                }
                None => {
                    registry.close(tracked);
                    return Err(Refusal::Established(self.limits.max_connections));
                }
            }
        } else {
            registry.established += 1;
        }
        tracked.state.store(IDLE, Ordering::Release);
        // Always there: a connection in its handshake is in `handshaking`.
        if let Some(me) = me {
            registry.idle.insert(tracked.id, me);
        }
        Ok(evicted)
    }

    /// An authenticated request arrived on the connection between `local`
    /// and `remote`: it is never evicted from now on.
    pub(crate) fn requested(&self, local: SocketAddr, remote: SocketAddr, now: Instant) {
        let tracked = {
            let index = self.by_addr.read().unwrap_or_else(PoisonError::into_inner);
            match index.get(&(local, remote)) {
                // The common case, without the registry's lock.
                Some(t) if t.state() == ACTIVE || t.closing() => return,
                Some(t) => t.clone(),
                None => return,
            }
        };
        if tracked.state() == HANDSHAKE && self.establish(&tracked, now).is_err() {
            return;
        }
        let mut registry = self.registry();
        if tracked.state() == IDLE {
            registry.idle.remove(&tracked.id);
            tracked.state.store(ACTIVE, Ordering::Release);
        }
    }

    /// `tracked`'s socket closed: its slot and its share of its peer's count
    /// are free (unless they were freed when it was marked closing).
    pub(super) fn release(&self, tracked: &Tracked) {
        let mut registry = self.registry();
        let counted = match tracked.state() {
            HANDSHAKE => registry.handshaking.remove(&tracked.id).is_some(),
            IDLE => {
                registry.idle.remove(&tracked.id);
                registry.established -= 1;
                true
            }
            ACTIVE => {
                registry.established -= 1;
                true
            }
            _ => false,
        };
        if counted {
            registry.close(tracked);
        }
        drop(registry);
        if let Some(addrs) = tracked.addrs {
            let mut index = self.by_addr.write().unwrap_or_else(PoisonError::into_inner);
            if index.get(&addrs).is_some_and(|t| t.id == tracked.id) {
                index.remove(&addrs);
            }
        }
    }
}

/// The interceptor in front of the token check (`inner`): a call it lets
/// through marks its connection as a client's, which is then never evicted
/// ([`ConnectionAdmission::evict_idle_after`]). Health is not behind it, so a
/// connection that only checks health stays idle.
#[derive(Debug, Clone)]
pub(crate) struct Vouched<I> {
    pub(super) inner: I,
    pub(super) admission: Arc<Admission>,
}

impl<I> Vouched<I> {
    pub(crate) fn new(inner: I, admission: Arc<Admission>) -> Self {
        Self { inner, admission }
    }
}

impl<I: Interceptor> Interceptor for Vouched<I> {
    fn call(&mut self, request: tonic::Request<()>) -> Result<tonic::Request<()>, tonic::Status> {
        let request = self.inner.call(request)?;
        if let (Some(local), Some(remote)) = (request.local_addr(), request.remote_addr()) {
            self.admission.requested(local, remote, Instant::now());
        }
        Ok(request)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn addr(s: &str) -> SocketAddr {
        s.parse().unwrap()
    }

    fn admission(max_connections: usize, max_per_peer: usize) -> Admission {
        Admission::new(
            ConnectionLimits { max_connections, handshake_timeout: Duration::from_secs(10) },
            ConnectionAdmission { max_per_peer, evict_idle_after: Duration::from_secs(1) },
        )
    }

    const LOCAL: &str = "127.0.0.1:50051";

    /// Accepts a connection from `peer` at `at`.
    fn accept(a: &Admission, peer: &str, at: Instant) -> Result<(Arc<Tracked>, Evicted), Refusal> {
        a.accept(Some(addr(LOCAL)), addr(peer), at)
    }

    #[test]
    fn a_full_handshake_phase_closes_its_oldest_only_past_the_grace() {
        let a = admission(3, 100);
        let t0 = Instant::now();
        let ms = |v: u64| t0 + Duration::from_millis(v);
        let first: Vec<Arc<Tracked>> = (0..3).map(|i| accept(&a, &format!("10.0.0.1:{}", 1000 + i), ms(i)).unwrap().0).collect();
        // All three younger than a second: the newcomer is refused.
        assert_eq!(accept(&a, "10.0.0.2:1", ms(500)).unwrap_err(), Refusal::Handshakes(3));
        assert!(first.iter().all(|t| !t.closing()));
        // A second after the first was accepted, it makes room.
        let (_, evicted) = accept(&a, "10.0.0.2:2", ms(1000)).unwrap();
        assert_eq!(evicted, Evicted { own: false, handshake: true });
        assert!(first[0].closing() && !first[1].closing());
        // Its slot and its peer's count were freed at once; its socket's end changes nothing.
        a.release(&first[0]);
        assert_eq!(a.registry().per_peer.get(&PeerKey::of(addr("10.0.0.1:1").ip())), Some(&2));
        // Closing without a handshake frees its slot too.
        a.release(&first[1]);
        let (_, evicted) = accept(&a, "10.0.0.2:3", ms(1001)).unwrap();
        assert_eq!(evicted, Evicted::default());
        assert!(!first[2].closing());
    }

    #[test]
    fn a_full_house_evicts_the_oldest_idle_connection_past_the_grace_never_an_active_one() {
        let a = admission(2, 100);
        let t0 = Instant::now();
        let ms = |v: u64| t0 + Duration::from_millis(v);
        let (client, _) = accept(&a, "10.0.0.1:1", ms(0)).unwrap();
        let (idle, _) = accept(&a, "10.0.0.9:1", ms(1)).unwrap();
        assert_eq!(a.establish(&client, ms(2)), Ok(false));
        a.requested(addr(LOCAL), addr("10.0.0.1:1"), ms(3));
        assert_eq!(client.state(), ACTIVE);
        assert_eq!(a.establish(&idle, ms(3)), Ok(false));
        assert_eq!(idle.state(), IDLE);
        // Full: a newcomer before the idle one is a second old is refused...
        let (early, _) = accept(&a, "10.0.0.2:1", ms(500)).unwrap();
        assert_eq!(a.establish(&early, ms(500)), Err(Refusal::Established(2)));
        assert!(early.closing() && !idle.closing());
        a.release(&early);
        // ... one after it takes the idle one's slot, never the client's.
        let (late, _) = accept(&a, "10.0.0.2:2", ms(1001)).unwrap();
        assert_eq!(a.establish(&late, ms(1001)), Ok(true));
        assert!(idle.closing() && !client.closing() && late.state() == IDLE);
        a.release(&idle);
        // Now the client and `late` hold both slots; `late` is the one to go next.
        let (next, _) = accept(&a, "10.0.0.3:1", ms(2002)).unwrap();
        assert_eq!(a.establish(&next, ms(2002)), Ok(true));
        assert!(late.closing() && !client.closing());
        // With only active connections, nobody is evicted.
        a.requested(addr(LOCAL), addr("10.0.0.3:1"), ms(2003));
        let (last, _) = accept(&a, "10.0.0.4:1", ms(9000)).unwrap();
        assert_eq!(a.establish(&last, ms(9000)), Err(Refusal::Established(2)));
        assert!(!client.closing() && !next.closing());
    }

    #[test]
    fn one_peer_gets_at_most_its_cap_of_connections_counted_per_ipv4_address_or_ipv6_64() {
        let a = admission(100, 2);
        let t0 = Instant::now();
        let (one, _) = accept(&a, "10.0.0.1:1", t0).unwrap();
        accept(&a, "10.0.0.1:2", t0).unwrap();
        assert_eq!(accept(&a, "10.0.0.1:3", t0).unwrap_err(), Refusal::PerPeer(2));
        assert!(accept(&a, "10.0.0.2:1", t0).is_ok(), "another address is not affected");
        // The same IPv4 address, mapped into IPv6, is the same peer.
        assert_eq!(accept(&a, "[::ffff:10.0.0.1]:4", t0).unwrap_err(), Refusal::PerPeer(2));
        // An established connection still counts; a closed one does not.
        a.establish(&one, t0).unwrap();
        assert_eq!(accept(&a, "10.0.0.1:5", t0).unwrap_err(), Refusal::PerPeer(2));
        a.release(&one);
        assert!(accept(&a, "10.0.0.1:6", t0).is_ok());
        // A peer at its cap makes room from its own connections that made no
        // request, once past the grace; never from another peer's.
        let a2 = admission(100, 2);
        let (old, _) = accept(&a2, "10.0.0.1:1", t0).unwrap();
        let (client, _) = accept(&a2, "10.0.0.1:2", t0).unwrap();
        a2.requested(addr(LOCAL), addr("10.0.0.1:2"), t0);
        assert_eq!(client.state(), ACTIVE);
        let (other, _) = accept(&a2, "10.0.0.5:1", t0).unwrap();
        let late = t0 + Duration::from_secs(2);
        let (_, evicted) = accept(&a2, "10.0.0.1:3", late).unwrap();
        assert_eq!(evicted, Evicted { own: true, handshake: false });
        assert!(old.closing() && !client.closing() && !other.closing());
        // Now its two are the client (active) and the new one (young): refused.
        assert_eq!(accept(&a2, "10.0.0.1:4", late).unwrap_err(), Refusal::PerPeer(2));
        // IPv6: one /64 is one peer.
        accept(&a, "[2001:db8:1:2::1]:1", t0).unwrap();
        accept(&a, "[2001:db8:1:2:ffff::9]:1", t0).unwrap();
        assert_eq!(accept(&a, "[2001:db8:1:2::7]:1", t0).unwrap_err(), Refusal::PerPeer(2));
        assert!(accept(&a, "[2001:db8:1:3::1]:1", t0).is_ok());
    }

    #[test]
    fn released_connections_leave_nothing_behind() {
        let a = admission(4, 4);
        let t0 = Instant::now();
        for round in 0..50u16 {
            let peer = format!("10.0.0.1:{}", 1000 + round);
            let (t, _) = accept(&a, &peer, t0).unwrap();
            if round % 2 == 0 {
                a.establish(&t, t0).unwrap();
            }
            if round % 3 == 0 {
                a.requested(addr(LOCAL), addr(&peer), t0);
            }
            a.release(&t);
        }
        let r = a.registry();
        assert!(r.handshaking.is_empty() && r.idle.is_empty() && r.established == 0 && r.per_peer.is_empty(), "{r:?}");
        drop(r);
        assert!(a.by_addr.read().unwrap().is_empty());
    }
}
